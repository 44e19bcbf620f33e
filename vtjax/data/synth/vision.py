"""Side-webcam frames by vectorised ray casting: table, wall, DIGIT, bracket, wrist and object.

The camera emulates a 640x480 webcam (f = 600 px) squashed to a square, as the paper's resize does:
fx = 600 n / 640, fy = 600 n / 480 at an internal size n. Small outputs are rendered at n = 128 and
area-downsampled, so millimetre objects do not vanish between pixel centres. The static table and
wall are cast once per trial; per frame only the screen boxes of the moving parts and their shadows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .physics import BODY_HALF, GEL_H_MM, GEL_W_MM, MOUNT_HALF, WRIST_RADIUS
from .tactile import ball_rotation, ball_texture, noise_at_size

AMBIENT, DIFFUSE, SHADOW = 0.35, 0.7, 0.4
WALL_Y = 0.40
WRIST_TOP = 0.30  # well above the top of the view
MOUNT_ABOVE = 0.03  # the bracket rises this far above the DIGIT, up to the wrist
OBJECT_PARTS = ("ball", "shaft", "head")
MIN_INTERNAL = 128  # supersample smaller outputs up to this size
FINISHES = {  # screw albedo, specular strength, exponent
    "zinc": ((0.62, 0.63, 0.66), 0.6, 40.0),
    "black_oxide": ((0.10, 0.10, 0.11), 0.4, 30.0),
    "brass": ((0.70, 0.55, 0.25), 0.6, 40.0),
}
TABLES = {"wood": (0.55, 0.38, 0.24), "grey": (0.45, 0.46, 0.48), "white": (0.80, 0.79, 0.76)}
BODY_COLOR, GEL_COLOR, WRIST_COLOR = (0.09, 0.09, 0.10), (0.62, 0.63, 0.66), (0.72, 0.74, 0.78)


@dataclass
class Camera:
    """Pinhole camera: eye [3], rows of rot = (right, down, forward), intrinsics at size n."""

    eye: np.ndarray
    rot: np.ndarray
    fx: float
    fy: float
    n: int
    size: int

    def rays(self) -> np.ndarray:
        """Unit ray directions [n, n, 3] float32 through the pixel centres."""
        c = np.arange(self.n, dtype=np.float64) + 0.5 - self.n / 2
        x, y = np.meshgrid(c / self.fx, c / self.fy)
        d = x[..., None] * self.rot[0] + y[..., None] * self.rot[1] + self.rot[2]
        return (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(np.float32)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World points [..., 3] -> (row, col, depth), in pixels of the internal size n."""
        cam = (points - self.eye) @ self.rot.T
        depth = cam[..., 2]
        safe = np.where(depth > 1e-6, depth, 1e-6)
        return (
            self.fy * cam[..., 1] / safe + self.n / 2,
            self.fx * cam[..., 0] / safe + self.n / 2,
            depth,
        )


def make_camera(cam: dict, size: int) -> Camera:
    n = size if size >= MIN_INTERNAL else size * math.ceil(MIN_INTERNAL / size)
    eye, target = np.array(cam["eye"]), np.array(cam["target"])
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    roll = math.radians(cam["roll_deg"])
    right, down = (
        math.cos(roll) * right + math.sin(roll) * down,
        -math.sin(roll) * right + math.cos(roll) * down,
    )
    fx = 600.0 * n / 640.0 * cam["focal_scale"]
    fy = 600.0 * n / 480.0 * cam["focal_scale"]
    return Camera(eye, np.stack([right, down, forward]), fx, fy, n, size)


def light_direction(cam: dict) -> np.ndarray:
    """Unit vector towards the (directional) light."""
    az, el = math.radians(cam["light_azimuth_deg"]), math.radians(cam["light_elevation_deg"])
    return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])


@dataclass
class Static:
    """The per-trial static scene at internal size n: shaded colour, depth, table points."""

    color: np.ndarray  # [n, n, 3] lit colour
    t: np.ndarray  # [n, n] ray distance
    points: np.ndarray  # [n, n, 3] hit points
    is_table: np.ndarray  # [n, n] bool
    shadow_ratio: np.ndarray  # [n, n] colour factor where a moving part shadows the table


def static_scene(camera: Camera, rays: np.ndarray, params: dict, light: np.ndarray) -> Static:
    """Table plane z = 0 with low-frequency texture, and a wall at y = WALL_Y behind it."""
    scene = params["scene"]
    eye = camera.eye
    with np.errstate(divide="ignore", invalid="ignore"):
        t_table = np.where(rays[..., 2] < 0, -eye[2] / rays[..., 2], np.inf)
        t_wall = np.where(rays[..., 1] > 0, (WALL_Y - eye[1]) / rays[..., 1], np.inf)
    points_table = eye + t_table[..., None] * rays
    is_table = np.isfinite(t_table) & (points_table[..., 1] < WALL_Y)
    t = np.where(is_table, t_table, t_wall).astype(np.float32)
    points = (eye + t[..., None] * rays).astype(np.float32)
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    waves = np.zeros_like(x)
    for angle, wavelength_mm, phase in scene["table_waves"]:
        along = math.cos(angle) * x + math.sin(angle) * y
        waves += np.sin(2 * math.pi * along / (wavelength_mm / 1000.0) + phase)
    table = np.asarray(TABLES[scene["table"]], dtype=np.float32) * (1.0 + 0.02 * waves)[..., None]
    if scene["table"] == "wood":
        grain = np.sin(2 * math.pi * y / 0.012 + 3.0 * np.sin(2 * math.pi * x / 0.08))
        table *= (1.0 + 0.05 * grain)[..., None]
    wall = scene["wall_grey"] * (0.9 + 0.5 * np.clip(z, 0.0, 0.2))[..., None] * np.ones(3)
    albedo = np.where(is_table[..., None], table, wall).astype(np.float32)
    lambert_table = max(0.0, float(light[2]))
    lambert_wall = max(0.0, -float(light[1]))
    lambert = np.where(is_table, lambert_table, lambert_wall)
    lit = AMBIENT + DIFFUSE * lambert
    ratio = (AMBIENT + DIFFUSE * SHADOW * lambert) / lit
    return Static(albedo * lit[..., None], t, points, is_table, ratio.astype(np.float32))


@dataclass
class Prim:
    """A moving primitive: "box" (yawed), "cyl" (finite, axis a) or "sphere"."""

    kind: str
    centre: np.ndarray
    size: tuple  # box: half extents; cyl: (radius, half length); sphere: (radius,)
    axis: np.ndarray | None = None  # cyl axis, or the box's local x (yaw) direction
    name: str = ""

    def corners(self) -> np.ndarray:
        """[8, 3] corners of a box that encloses the primitive (for its screen box)."""
        signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
        if self.kind == "box":
            x = self.axis
            y = np.array([-x[1], x[0], 0.0])
            basis = np.stack([x, y, [0.0, 0.0, 1.0]]) * np.asarray(self.size)[:, None]
            return self.centre + signs @ basis
        if self.kind == "sphere":
            return self.centre + signs * self.size[0]
        r, half = self.size
        ends = self.centre + np.array([[-half], [half]]) * self.axis
        return (ends[:, None, :] + signs[None] * r).reshape(-1, 3)

    def hit(self, origin: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Nearest ray distance t [N] (inf: miss); origins [3] or [N, 3], directions [N, 3]."""
        o = origin - self.centre
        with np.errstate(divide="ignore", invalid="ignore"):
            if self.kind == "sphere":
                return _hit_sphere(o, d, self.size[0])
            if self.kind == "cyl":
                return _hit_cyl(o, d, self.axis, *self.size)
            return _hit_box(o, d, self.axis, np.asarray(self.size, dtype=np.float32))

    def normal(self, p: np.ndarray) -> np.ndarray:
        """Outward unit normals [N, 3] at surface points p [N, 3]."""
        q = p - self.centre
        if self.kind == "sphere":
            return q / self.size[0]
        if self.kind == "cyl":
            r, half = self.size
            s = q @ self.axis
            radial = q - s[:, None] * self.axis
            radial /= np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-9)
            cap = np.abs(s) >= half * (1 - 1e-3)
            return np.where(cap[:, None], np.sign(s)[:, None] * self.axis, radial)
        local = self.to_local(q)
        face = np.argmax(np.abs(local) / np.asarray(self.size), axis=1)
        n_local = np.zeros_like(local)
        n_local[np.arange(len(local)), face] = np.sign(local[np.arange(len(local)), face])
        x = self.axis
        y = np.array([-x[1], x[0], 0.0])
        return n_local[:, :1] * x + n_local[:, 1:2] * y + n_local[:, 2:] * np.array([0, 0, 1.0])

    def to_local(self, q: np.ndarray) -> np.ndarray:
        """Box-frame coordinates (x along the box's axis, z up) of world offsets q [N, 3]."""
        c, s = self.axis[0], self.axis[1]
        return np.stack([c * q[:, 0] + s * q[:, 1], -s * q[:, 0] + c * q[:, 1], q[:, 2]], axis=1)


def _hit_sphere(o: np.ndarray, d: np.ndarray, radius: float) -> np.ndarray:
    b = (o * d).sum(-1)
    c = (o * o).sum(-1) - radius**2
    disc = b * b - c
    t = -b - np.sqrt(disc)
    return np.where((disc >= 0) & (t > 1e-6), t, np.inf)


def _hit_cyl(o: np.ndarray, d: np.ndarray, a: np.ndarray, radius: float, half: float):
    da, oa = d @ a, o @ a
    dp, op = d - da[:, None] * a, o - oa[..., None] * a
    qa = (dp * dp).sum(-1)
    qb = (op * dp).sum(-1)
    qc = (op * op).sum(-1) - radius**2
    disc = qb * qb - qa * qc
    t_side = (-qb - np.sqrt(disc)) / qa
    side_ok = (disc >= 0) & (t_side > 1e-6) & (np.abs(oa + t_side * da) <= half)
    best = np.where(side_ok, t_side, np.inf)
    for end in (-half, half):
        t_cap = (end - oa) / da
        p = op + t_cap[:, None] * dp
        cap_ok = (t_cap > 1e-6) & ((p * p).sum(-1) <= radius**2)
        best = np.where(cap_ok & (t_cap < best), t_cap, best)
    return best


def _hit_box(o: np.ndarray, d: np.ndarray, x_axis: np.ndarray, half: np.ndarray):
    c, s = x_axis[0], x_axis[1]
    ol = np.stack([c * o[..., 0] + s * o[..., 1], -s * o[..., 0] + c * o[..., 1], o[..., 2]], -1)
    dl = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], -1)
    t1, t2 = (-half - ol) / dl, (half - ol) / dl
    t_near = np.minimum(t1, t2).max(-1)
    t_far = np.maximum(t1, t2).min(-1)
    return np.where((t_far >= t_near) & (t_near > 1e-6), t_near, np.inf)


def scene_prims(params: dict, kin: dict, k: int, with_object: bool = True) -> list[Prim]:
    """The moving primitives at frame k: DIGIT, bracket, wrist and (optionally) the object."""
    n = kin["n"]
    body = kin["body"][k]
    hx, hu, hz = BODY_HALF
    mount_half_z = hz + MOUNT_ABOVE / 2
    mount = body - n * (hx + MOUNT_HALF[0]) + [0.0, 0.0, MOUNT_ABOVE / 2]
    mount_top = mount[2] + mount_half_z
    wrist_half = (WRIST_TOP - mount_top) / 2
    wrist = np.array([mount[0], mount[1], mount_top + wrist_half])
    prims = [
        Prim("box", body, (hx, hu, hz), n, "body"),
        Prim("box", mount, (MOUNT_HALF[0], MOUNT_HALF[1], mount_half_z), n, "mount"),
        Prim("cyl", wrist, (WRIST_RADIUS, wrist_half), np.array([0.0, 0.0, 1.0]), "wrist"),
    ]
    if not with_object:
        return prims
    obj = params["object"]
    centre = kin["centre"][k]
    if obj["kind"] == "ball":
        return [*prims, Prim("sphere", centre, (obj["radius_mm"] / 1000.0,), None, "ball")]
    yaw = kin["obj_yaw"][k]
    a = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    length, head_len = obj["length_mm"] / 1000.0, obj["head_length_mm"] / 1000.0
    side = obj["head_side"]
    shaft_c = centre - a * side * head_len / 2
    head_c = centre + a * side * (length / 2 - head_len / 2)
    return [
        *prims,
        Prim("cyl", shaft_c, (obj["radius_mm"] / 1000.0, (length - head_len) / 2), a, "shaft"),
        Prim("cyl", head_c, (obj["head_radius_mm"] / 1000.0, head_len / 2), a, "head"),
    ]


def screen_box(camera: Camera, points: np.ndarray) -> tuple[int, int, int, int]:
    """(r0, r1, c0, c1) pixel box, clipped to the image, around projected points [N, 3]."""
    rows, cols, depth = camera.project(points)
    n = camera.n
    if np.any(depth <= 1e-3):
        return 0, n, 0, n
    r0, r1 = int(np.floor(rows.min())) - 1, int(np.ceil(rows.max())) + 2
    c0, c1 = int(np.floor(cols.min())) - 1, int(np.ceil(cols.max())) + 2
    return max(r0, 0), min(r1, n), max(c0, 0), min(c1, n)


def shadow_points(points: np.ndarray, light: np.ndarray) -> np.ndarray:
    """Where points [N, 3] cast their shadow on the table z = 0 (along -light)."""
    return points - (points[:, 2:] / light[2]) * light


def albedo_and_spec(prim: Prim, p: np.ndarray, params: dict, kin: dict, k: int):
    """Per-pixel albedo [N, 3] and (specular strength, exponent) of a primitive."""
    obj = params["object"]
    ones = np.ones((len(p), 1), dtype=np.float32)
    if prim.name == "body":
        local = prim.to_local(p - prim.centre)
        on_gel = (
            (local[:, 0] > BODY_HALF[0] * 0.999)
            & (np.abs(local[:, 1]) < GEL_W_MM / 2000.0)
            & (np.abs(local[:, 2]) < GEL_H_MM / 2000.0)
        )
        return np.where(on_gel[:, None], GEL_COLOR, BODY_COLOR), (0.15, 20.0)
    if prim.name == "mount":
        return ones * params["scene"]["mount_color"], (0.05, 10.0)
    if prim.name == "wrist":
        return ones * WRIST_COLOR, (0.25, 20.0)
    if prim.name == "ball":
        rot = ball_rotation(obj, kin["roll"][k], kin["u"])
        body = (((p - prim.centre) / prim.size[0]) @ rot).astype(np.float32)
        mix = ball_texture(body, obj)[:, None]
        c0, c1 = np.asarray(obj["colors"][0]), np.asarray(obj["colors"][1])
        return (1 - mix) * c0 + mix * c1, (0.2, 30.0)
    color, ks, exponent = FINISHES[obj["finish"]]
    return ones * np.asarray(color), (ks, exponent)


def id_buffer(camera: Camera, rays: np.ndarray, static: Static, prims: list[Prim]) -> tuple:
    """Nearest surface per pixel at internal size n: (ray distance [n, n] float32, primitive index
    [n, n] int16 (-1: the static table or wall), screen box of each primitive, and the count of
    pixels where the object is in front of the static scene, finger or not)."""
    zbuf = static.t.copy()
    ids = np.full(zbuf.shape, -1, dtype=np.int16)
    boxes = []
    object_total = 0
    for index, prim in enumerate(prims):
        r0, r1, c0, c1 = box = screen_box(camera, prim.corners())
        boxes.append(box)
        if r1 <= r0 or c1 <= c0:
            continue
        t = prim.hit(camera.eye, rays[r0:r1, c0:c1].reshape(-1, 3)).reshape(r1 - r0, c1 - c0)
        if prim.name in OBJECT_PARTS:
            object_total += int(np.count_nonzero(t < static.t[r0:r1, c0:c1]))
        sub = zbuf[r0:r1, c0:c1]
        win = t < sub
        sub[win] = t[win]
        ids[r0:r1, c0:c1][win] = index
    return zbuf, ids, boxes, object_total


def render_frame(
    camera: Camera,
    rays: np.ndarray,
    static: Static,
    prims: list[Prim],
    params: dict,
    kin: dict,
    k: int,
    light: np.ndarray,
) -> tuple[np.ndarray, float]:
    """Linear colour [n, n, 3] float32 of frame k, and the object's visible fraction.

    The visible fraction counts object pixels that are nearest among all surfaces, over those
    where the object is in front of the static scene (i.e. would be seen without the finger).
    """
    zbuf, ids, boxes, object_total = id_buffer(camera, rays, static, prims)
    color = static.color.copy()
    for index, (prim, (r0, r1, c0, c1)) in enumerate(zip(prims, boxes, strict=True)):
        if r1 <= r0 or c1 <= c0:
            continue
        mine = ids[r0:r1, c0:c1] == index
        if not mine.any():
            continue
        d = rays[r0:r1, c0:c1][mine]
        p = camera.eye + zbuf[r0:r1, c0:c1][mine][:, None] * d
        normal = prim.normal(p)
        albedo, (ks, exponent) = albedo_and_spec(prim, p, params, kin, k)
        lambert = np.clip(normal @ light, 0.0, None)[:, None]
        half = light - d
        half /= np.linalg.norm(half, axis=1, keepdims=True)
        spec = ks * np.clip((normal * half).sum(1), 0.0, None)[:, None] ** exponent
        color[r0:r1, c0:c1][mine] = albedo * (AMBIENT + DIFFUSE * lambert) + spec
    cast_shadows(camera, rays, static, prims, ids, color, light)
    mine = [i for i, prim in enumerate(prims) if prim.name in OBJECT_PARTS]
    visible = int(np.count_nonzero(np.isin(ids, mine)))
    return color, (visible / object_total if object_total else 0.0)


def cast_shadows(camera, rays, static, prims, ids, color, light) -> None:
    """Darken table pixels whose ray towards the light hits a moving part (in place)."""
    shadowed = np.zeros(ids.shape, dtype=bool)
    for prim in prims:
        corners = prim.corners()
        r0, r1, c0, c1 = screen_box(camera, shadow_points(corners, light))
        if r1 <= r0 or c1 <= c0:
            continue
        cand = static.is_table[r0:r1, c0:c1] & (ids[r0:r1, c0:c1] < 0)
        cand &= ~shadowed[r0:r1, c0:c1]
        if not cand.any():
            continue
        origins = static.points[r0:r1, c0:c1][cand]
        d = np.broadcast_to(light.astype(np.float32), origins.shape)
        hit = np.isfinite(prim.hit(origins, d))
        shadowed[r0:r1, c0:c1][cand] = hit
    color[shadowed] *= static.shadow_ratio[shadowed][:, None]


def contact_box(
    camera: Camera, params: dict, kin: dict, k: int, cover_object: bool = False
) -> list[float]:
    """(y0, x0, y1, x1) frame fractions around the region where the gel meets the object.

    A 3-D box from 4 mm behind the gel face to 16 mm ahead of it, +-16 mm across, from the table to
    3 mm above the gel, projected and clipped to the frame (at least one pixel wide). With
    ``cover_object`` (the "interaction" framing) it also reaches over the object in contact: ahead
    to 4 mm past the object's depth, across to 2 mm past a ball's radius, up to 2 mm above it.
    """
    n, u = kin["n"], kin["u"]
    face = kin["body"][k] + n * BODY_HALF[0]
    ahead, across = 0.016, 0.016
    top = face[2] + GEL_H_MM / 2000.0 + 0.003
    if cover_object:
        obj = params["object"]
        radius = obj["radius_mm"] / 1000.0
        if obj["kind"] == "ball":
            ahead, across = max(ahead, 2 * radius + 0.004), max(across, radius + 0.002)
            top = max(top, 2 * radius + 0.002)
        else:
            ahead = max(ahead, 2 * obj["head_radius_mm"] / 1000.0 + 0.004)
    signs = [(a, b, c) for a in (-0.004, ahead) for b in (-across, across) for c in (0.0, top)]
    pts = np.array([[*(face[:2] + a * n[:2] + b * u[:2]), c] for a, b, c in signs])
    rows, cols, _ = camera.project(pts)
    size = camera.n
    r0, r1 = np.clip([rows.min(), rows.max()], 0, size) / size
    c0, c1 = np.clip([cols.min(), cols.max()], 0, size) / size
    pixel = 1.0 / camera.size
    r0, c0 = min(r0, 1.0 - pixel), min(c0, 1.0 - pixel)
    return [float(r0), float(c0), float(max(r1, r0 + pixel)), float(max(c1, c0 + pixel))]


def finish(color: np.ndarray, camera: Camera, cam: dict, rng: np.random.Generator) -> np.ndarray:
    """Exposure, white balance, downsample to the output size, lens blur, noise (`cam["noise"]`
    is the std at 256 px) -> uint8 RGB."""
    gain = cam["exposure"] * np.asarray(cam["white_balance"], dtype=np.float32)
    img = color * gain * 255.0
    if camera.n != camera.size:
        img = cv2.resize(img, (camera.size, camera.size), interpolation=cv2.INTER_AREA)
    img = cv2.GaussianBlur(img, (0, 0), 0.5)
    noise = noise_at_size(cam["noise"], camera.size)
    img = img + noise * rng.standard_normal(img.shape, dtype=np.float32)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)
