"""Scene sampling and planar quasi-static "physics" of the synthetic pushes (docs/data-format.md).

World frame = robot base: x forward, y left, z up, metres; the table is z = 0. The DIGIT gel faces
the push direction n. Gel coordinates (millimetres): u = z x n horizontal across the gel, v = z up,
w = n out of the gel towards the object. Everything here is independent of the image size, so one
seed gives the same motion at every resolution.
"""

from __future__ import annotations

import math

import numpy as np

GEL_W_MM, GEL_H_MM = 20.0, 27.0  # DIGIT sensing area: width along u, height along v
BODY_HALF = (0.009, 0.012, 0.0145)  # DIGIT housing half extents along n, u, z (m)
MOUNT_HALF = (0.004, 0.035)  # 3-D printed bracket behind the DIGIT: half thickness, half width
WRIST_RADIUS = 0.032  # UR wrist, a vertical cylinder above the bracket
TCP_ABOVE_GEL = 0.04  # the reported TCP sits this far above the gel centre
SUBSTEPS = 10  # physics substeps per frame
CONTACT_MM = 0.05  # indentation from which a frame counts as "in contact"
FIRST_CHANGE_FRAME = 6  # mid-trial speed changes start after the 4-frame training context (+2)
U_SAMPLES = np.linspace(
    -GEL_W_MM / 2, GEL_W_MM / 2, 81
)  # where the screw's nearest point is sought
FOCAL_PX = 600.0  # the webcam's focal length on its 640 x 480 sensor
FRAME_SHARE = 0.85  # the planned interaction fills this share of the frame (framing "interaction")
FRAMED_TRAVEL_MAX = 0.045  # m: planned travel cap of framed pushes, so that they stay zoomed in
ROLL_OUT_A_ROLL = (0.02, 0.8)  # m/s^2, log-uniform: the roll_out scene's hidden deceleration
ROLL_OUT_DEPTH_MM = (0.25, 0.3)  # roll_out's rest indentation: 0.25 + 0.3 ln(a_roll / 0.02) mm
ROLL_OUT_ALLOWANCE = 0.06  # m framed ahead of the roll_out push for the ball rolling on
APPROACH_GAP_MM = (4.0, 30.0)  # the approach scene's gap ahead of the gel
WORKSPACE_X = (0.37, 0.63)  # what the side camera sees well along x
WORKSPACE_Y = (-0.09, 0.13)  # and along its depth axis y
BALL_SIZES = {"small": (15.0, 20.0), "medium": (20.0, 25.0), "large": (25.0, 30.0)}
BALL_TEXTURES = ("nubs", "dimples", "stripes", "checker")
SCREW_FINISHES = ("zinc", "black_oxide", "brass")
SPEED_CHANGES = ("slow", "stop", "pause", "speed_up")
DIRECTIONS = (("x", 1), ("x", -1), ("y", 1), ("y", -1))
MOUNT_COLORS = (  # 3-D printed bracket: white, black, orange, blue, grey
    (0.85, 0.85, 0.82),
    (0.12, 0.12, 0.13),
    (0.90, 0.45, 0.10),
    (0.15, 0.35, 0.75),
    (0.55, 0.56, 0.58),
)


def push_axes(axis: str, direction: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Push direction n, gel horizontal axis u = z x n (both [3]) and tool yaw psi (rad)."""
    n = np.array([direction, 0.0, 0.0] if axis == "x" else [0.0, direction, 0.0])
    u = np.cross([0.0, 0.0, 1.0], n)
    return n, u, math.atan2(n[1], n[0])


def tool_rotvec(psi: float) -> np.ndarray:
    """UR rotation vector of Rz(psi) Rx(pi) (tool pointing down): a half turn about a horizontal
    axis at angle psi/2, written with the sign that makes it continuous in psi in (-pi, pi]."""
    return math.pi * np.array([math.cos(psi / 2), math.sin(psi / 2), 0.0])


def uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def sample_object(rng: np.random.Generator, kind: str) -> dict:
    """Object geometry, appearance and hidden dynamics (a_roll, mu, roll mode)."""
    if kind == "screw":
        r = uniform(rng, 2.0, 4.0)
        return {
            "kind": "screw",
            "length_mm": uniform(rng, 30.0, 60.0),
            "radius_mm": r,
            "pitch_mm": uniform(rng, 0.7, 1.5),
            "thread_depth_mm": uniform(rng, 0.1, 0.2),
            "head_radius_mm": r * uniform(rng, 1.6, 2.0),
            "head_length_mm": uniform(rng, 3.0, 5.0),
            "head_side": int(rng.choice([-1, 1])),
            "finish": str(rng.choice(SCREW_FINISHES)),
            "yaw0_deg": uniform(rng, -20.0, 20.0),
            "mu": uniform(rng, 0.2, 0.8),
            "mode": "roll" if rng.random() < 0.2 else "slide",
        }
    size = kind.split("_", 1)[1]
    texture = str(rng.choice(BALL_TEXTURES))
    colors = [hsv_color(rng) for _ in range(2)]
    return {
        "kind": "ball",
        "size": size,
        "radius_mm": uniform(rng, *BALL_SIZES[size]),
        "texture": texture,
        "n_bumps": int(rng.integers(40, 301)),
        "n_bands": int(rng.integers(3, 9)),
        "colors": colors,
        "rotation0": [float(a) for a in rng.normal(0.0, 1.5, size=3)],
        "a_roll": uniform(rng, 0.05, 0.6),
    }


def hsv_color(rng: np.random.Generator) -> list[float]:
    """A saturated random colour as RGB fractions."""
    h, s, v = rng.uniform(0, 1), rng.uniform(0.5, 0.9), rng.uniform(0.45, 0.95)
    k = (np.array([5.0, 3.0, 1.0]) + h * 6.0) % 6.0
    rgb = v - v * s * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)
    return [float(c) for c in rgb]


def sample_motion(rng: np.random.Generator, frames: int) -> dict:
    """Finger motion profile; a speed change, if any, comes at FIRST_CHANGE_FRAME or later."""
    motion = {
        "start_delay_frames": int(rng.integers(0, 7)),
        "accel": uniform(rng, 0.1, 0.8),
        "cruise": uniform(rng, 0.02, 0.08),
        "travel": uniform(rng, 0.04, 0.15),
        "brake": uniform(rng, 0.2, 1.0),
        "change": None,
    }
    if rng.random() < 0.5 and frames - 4 > FIRST_CHANGE_FRAME:
        kind = str(rng.choice(SPEED_CHANGES))
        factor = {"slow": (0.2, 0.6), "speed_up": (1.3, 1.8)}.get(kind, (0.0, 0.0))
        motion["change"] = {
            "frame": int(rng.integers(FIRST_CHANGE_FRAME, frames - 4)),
            "kind": kind,
            "factor": uniform(rng, *factor) if kind in ("slow", "speed_up") else 0.0,
            "rate": uniform(rng, 0.3, 1.5),
            "pause_frames": int(rng.integers(3, 7)),
        }
    return motion


def sample_params(
    rng: np.random.Generator,
    kind: str,
    axis: str,
    direction: int,
    frames: int,
    framing: str = "interaction",
    variant: str = "push",
    fps: float = 20.0,
):
    """Every random choice of one trial, as a JSON-able dict (stored in meta.json).

    kind: "screw" or "ball_small" / "ball_medium" / "ball_large". framing: "interaction" (the
    camera framed on this trial's planned push, FRAMINGS) or "wide" (the fixed side view of
    generator version 2: with variant "push" it draws exactly the version-2 parameters). variant:
    "push" or a positive-control scene of VARIANTS (docs/data-format.md section 5).
    """
    if framing not in FRAMINGS:
        raise ValueError(f"framing must be one of {FRAMINGS}, not {framing!r}")
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {sorted(VARIANTS)}, not {variant!r}")
    obj = sample_object(rng, kind)
    motion = sample_motion(rng, frames)
    contact = {
        "gap_mm": uniform(rng, 0.0, 20.0),
        "offset_mm": uniform(rng, -6.0, 6.0),
        "drift_mm_s": 1.0,
    }
    if obj["kind"] == "screw":
        # The gel's lower edge 1-3 mm above the table, but below the screw axis so it is touched.
        contact["gel_bottom_mm"] = uniform(rng, 1.0, min(3.0, obj["radius_mm"] - 0.5))
    else:
        contact["gel_centre_above_equator_mm"] = uniform(rng, -1.0, 1.0)
    VARIANTS[variant](rng, obj, motion, contact, framing)
    start = sample_start(rng, axis, direction, motion, contact, obj)
    camera = {
        "eye": [base + uniform(rng, -0.01, 0.01) for base in (0.50, -0.30, 0.13)],
        "target": [base + uniform(rng, -0.005, 0.005) for base in (0.50, 0.0, 0.02)],
        "roll_deg": uniform(rng, -2.0, 2.0),
        "focal_scale": uniform(rng, 0.95, 1.05),
        "exposure": uniform(rng, 0.9, 1.1),
        "white_balance": [uniform(rng, 0.95, 1.05) for _ in range(3)],
        "light_azimuth_deg": -120.0 + uniform(rng, -10.0, 10.0),
        "light_elevation_deg": uniform(rng, 50.0, 70.0),
        "noise": 2.0,
    }
    look = {
        "table": str(rng.choice(["wood", "grey", "white"])),
        "table_waves": [
            [uniform(rng, 0, 2 * math.pi), uniform(rng, 60.0, 200.0), uniform(rng, 0, 2 * math.pi)]
            for _ in range(3)
        ],
        "wall_grey": uniform(rng, 0.55, 0.85),
        "mount_color": [float(c) for c in rng.choice(MOUNT_COLORS)],
    }
    tactile = {
        "glow_jitter": [[uniform(rng, -0.05, 0.05) for _ in range(2)] for _ in range(3)],
        "glow_gain": [uniform(rng, 0.9, 1.1) for _ in range(3)],
        "gain": 175.0 * uniform(rng, 0.85, 1.15),
        "noise": uniform(rng, 1.5, 3.5),
        "pattern_seed": int(rng.integers(0, 2**31 - 1)),
    }
    params = {
        "object": obj,
        "axis": axis,
        "direction": direction,
        "start": start,
        "motion": motion,
        "contact": contact,
        "camera": camera,
        "scene": look,
        "tactile": tactile,
    }
    if framing == "interaction":
        # Drawn last, so that the "wide" framing keeps every earlier draw of version 2.
        params["camera"] = frame_interaction(rng, params, frames, fps, variant)
    if variant != "push":
        params["variant"] = variant
    return params


def log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def vary_push(rng, obj: dict, motion: dict, contact: dict, framing: str) -> None:
    """The paper's pushes. Framed on the interaction, the planned travel is capped so that the
    zoomed camera keeps the whole push in view; the wide view keeps version 2's 4-15 cm."""
    if framing == "interaction":
        motion["travel"] = min(motion["travel"], FRAMED_TRAVEL_MAX)


def vary_roll_out(rng, obj: dict, motion: dict, contact: dict, framing: str) -> None:
    """Positive control touch -> vision: a ball 0-3 mm ahead of the gel, pushed fast along x
    from a start delay of 0-14 frames, and the finger stopping hard 4-7 frames later in every
    trial. The ball separates and rolls out a distance that its rolling deceleration a_roll sets:
    drawn log-uniformly and independently of everything vision and action show, and felt during
    the push as the gel's indentation (`rest_indentation_mm`)."""
    if obj["kind"] != "ball":
        raise ValueError("the roll_out scene pushes balls: use a ball kind")
    contact["gap_mm"] = uniform(rng, 0.0, 3.0)
    motion.update(
        start_delay_frames=int(rng.integers(0, 15)),
        accel=uniform(rng, 1.5, 2.5),
        cruise=uniform(rng, 0.09, 0.13),
        travel=0.10,
        brake=uniform(rng, 2.5, 4.0),
    )
    motion["change"] = {
        "frame": motion["start_delay_frames"] + int(rng.integers(4, 8)),
        "kind": "stop",
        "factor": 0.0,
        "rate": motion["brake"],  # harder than any a_roll: the ball always separates
        "pause_frames": 0,
    }
    obj["a_roll"] = log_uniform(rng, *ROLL_OUT_A_ROLL)


def vary_approach(rng, obj: dict, motion: dict, contact: dict, framing: str) -> None:
    """Positive control vision -> touch: a steady approach from a gap of 4-30 mm along x, so
    that contact begins at a frame the actions do not tell (the gap is seen, not commanded)."""
    contact["gap_mm"] = uniform(rng, *APPROACH_GAP_MM)
    motion["cruise"] = uniform(rng, 0.025, 0.05)
    motion["travel"] = uniform(rng, 0.04, 0.07)  # past any gap, and drawn apart from it
    motion["change"] = None


VARIANTS = {"push": vary_push, "roll_out": vary_roll_out, "approach": vary_approach}
FRAMINGS = ("interaction", "wide")


def planned_finger_travel(motion: dict, frames: int, fps: float) -> float:
    """How far (m) the finger's commanded profile takes it by the last frame, object aside."""
    return float(finger_path(motion, frames, fps)[-1, -1, 0])


def interaction_box(params: dict, frames: int, fps: float, variant: str) -> tuple:
    """The planned interaction in the world: (centre [3], extent along x, along y, height) in m.

    Along the push it runs from the back of the bracket at the start to the object's far side at
    the end of the finger's planned travel (plus ROLL_OUT_ALLOWANCE for a ball rolling out);
    across it, the bracket's width or the object's; upwards, the object or the DIGIT, whichever
    is taller. It uses no hidden parameter, so the framing tells nothing the images do not.
    """
    obj, contact = params["object"], params["contact"]
    n, _, _ = push_axes(params["axis"], params["direction"])
    travel = planned_finger_travel(params["motion"], frames, fps)
    gap = contact["gap_mm"] / 1000.0
    if obj["kind"] == "ball":
        depth = across = height = 2 * obj["radius_mm"] / 1000.0
    else:
        depth = height = 2 * obj["head_radius_mm"] / 1000.0
        across = obj["length_mm"] / 1000.0
    across = max(2 * MOUNT_HALF[1], across + 2 * abs(contact["offset_mm"]) / 1000.0)
    back = -(BODY_HALF[0] + 2 * MOUNT_HALF[0])
    front = BODY_HALF[0] + gap + depth + max(travel - gap, 0.0)
    front += ROLL_OUT_ALLOWANCE if variant == "roll_out" else 0.0
    height = max(height, gel_centre_z(params) + BODY_HALF[2]) + 0.005
    centre = np.array([*params["start"], height / 2]) + n * (back + front) / 2
    along = front - back
    ext_x, ext_y = (along, across) if params["axis"] == "x" else (across, along)
    return centre, ext_x, ext_y, height


def frame_interaction(rng, params: dict, frames: int, fps: float, variant: str) -> dict:
    """The camera dict of the "interaction" framing: aimed at the planned interaction box,
    from a viewpoint drawn per trial (azimuth about the +y view, elevation, roll, zoom), at the
    distance where the box's near face fills FRAME_SHARE of the 640 x 480 frame's width or
    height (the camera looks along +y: x is across the image, y its depth).

    Exposure, white balance and light come from the shared draws of the camera dict."""
    view = {
        "azimuth_deg": uniform(rng, -10.0, 10.0),
        "elevation_deg": uniform(rng, 15.0, 28.0),
        "aim_jitter": [uniform(rng, -0.05, 0.05) for _ in range(3)],
    }
    roll_deg, zoom = uniform(rng, -3.0, 3.0), uniform(rng, 0.9, 1.1)
    centre, ext_x, ext_y, height = interaction_box(params, frames, fps, variant)
    target = centre + np.asarray(view["aim_jitter"]) * [ext_x, ext_y, height]
    fit = FOCAL_PX * max(ext_x / (FRAME_SHARE * 640), height / (FRAME_SHARE * 480))
    distance = fit + ext_y / 2
    az, el = math.radians(view["azimuth_deg"]), math.radians(view["elevation_deg"])
    forward = np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), -math.sin(el)])
    eye = target - distance * forward
    view.update(distance_m=float(distance), extent_m=[float(ext_x), float(ext_y), float(height)])
    return {
        **params["camera"],
        "eye": [float(c) for c in eye],
        "target": [float(c) for c in target],
        "roll_deg": roll_deg,
        "focal_scale": zoom,
        "framing": view,
    }


def object_reach_m(obj: dict, contact: dict) -> float:
    """How far ahead of the gel (along n) the object extends at the start."""
    size = 2 * obj["radius_mm"] if obj["kind"] == "ball" else 2 * obj["head_radius_mm"] + 8.0
    return (contact["gap_mm"] + size) / 1000.0


def sample_start(rng, axis: str, direction: int, motion: dict, contact: dict, obj: dict) -> list:
    """Finger start (x, y) such that the planned push stays in the camera's workspace.

    The planned travel is shortened when it cannot fit (the start is then at the workspace edge).
    """
    along, across = (WORKSPACE_X, WORKSPACE_Y) if axis == "x" else (WORKSPACE_Y, WORKSPACE_X)
    reach = object_reach_m(obj, contact) + BODY_HALF[0]
    room = along[1] - along[0] - reach - BODY_HALF[0]
    motion["travel"] = min(motion["travel"], room)
    slack = room - motion["travel"]
    offset = uniform(rng, 0.0, slack)
    a0 = along[0] + BODY_HALF[0] + offset if direction > 0 else along[1] - BODY_HALF[0] - offset
    c0 = uniform(rng, across[0] + 0.02, across[1] - 0.02)
    return [a0, c0] if axis == "x" else [c0, a0]


def screw_radius_profile(u_mm: np.ndarray, u0: float, alpha: float, obj: dict) -> np.ndarray:
    """Outer radius (mm) of the screw section at gel positions u (NaN beyond the screw's ends).

    The axial coordinate is s = (u - u0) / cos(alpha); the head covers the last head_length_mm
    at the head_side end.
    """
    s = (u_mm - u0) / math.cos(alpha)
    half = obj["length_mm"] / 2
    head = obj["head_side"] * s > half - obj["head_length_mm"]
    rr = np.where(head, obj["head_radius_mm"], obj["radius_mm"])
    return np.where(np.abs(s) <= half, rr, np.nan)


def near_extent_mm(obj: dict, u0: float, alpha: float) -> float:
    """Distance (mm) from the object's centre to its point nearest the gel plane, along n.

    For a yawed screw the nearest point is where its axis comes closest across the gel width.
    """
    if obj["kind"] == "ball":
        return obj["radius_mm"]
    rr = screw_radius_profile(U_SAMPLES, u0, alpha, obj)
    return float(np.nanmax(rr - math.tan(alpha) * (U_SAMPLES - u0)))


def finger_speed_target(t: float, s: float, v: float, motion: dict, fps: float):
    """(target speed, rate limit) of the finger at time t, travelled distance s and speed v."""
    if t < motion["start_delay_frames"] / fps:
        return 0.0, motion["accel"]
    cruise, rate_down = motion["cruise"], motion["brake"]
    change = motion["change"]
    if change is not None and t >= change["frame"] / fps:
        rate_down = change["rate"]
        if change["kind"] in ("slow", "speed_up"):
            cruise *= change["factor"]
        elif change["kind"] == "stop" or t < (change["frame"] + change["pause_frames"]) / fps:
            cruise = 0.0
    # Brake so as to stop at the planned travel distance.
    if motion["travel"] - s <= v * v / (2 * motion["brake"]) + 1e-6:
        return 0.0, motion["brake"]
    return cruise, motion["accel"] if cruise > v else rate_down


def finger_path(motion: dict, frames: int, fps: float) -> np.ndarray:
    """The finger's commanded motion along n at every substep: `[frames, SUBSTEPS, 3]` of
    (travelled distance s_f, speed v_f, acceleration) after each substep of (k-1, k]; frame 0,
    the start, has none (its row is unused)."""
    dt = 1.0 / (fps * SUBSTEPS)
    path = np.zeros((frames, SUBSTEPS, 3))
    s_f = v_f = 0.0
    for k in range(1, frames):
        for j in range(SUBSTEPS):
            t = ((k - 1) * SUBSTEPS + j + 1) * dt
            target, rate = finger_speed_target(t, s_f, v_f, motion, fps)
            v_new = v_f + float(np.clip(target - v_f, -rate * dt, rate * dt))
            accel, v_f = (v_new - v_f) / dt, v_new
            s_f += v_f * dt
            path[k, j] = s_f, v_f, accel
    return path


def contact_noise(params: dict, frames: int, fps: float, rng: np.random.Generator) -> tuple:
    """The dynamics stream's draws for `frames` frames: per-frame stick-slip jitter of the
    screw's indentation target `[frames]` (mm; zeros for balls, drawing nothing) and the
    lateral drift of the contact point per substep `[frames, SUBSTEPS]` (mm)."""
    dt = 1.0 / (fps * SUBSTEPS)
    is_ball = params["object"]["kind"] == "ball"
    jitter = rng.uniform(-0.05, 0.05, size=frames) if not is_ball else np.zeros(frames)
    sigma = params["contact"]["drift_mm_s"] * math.sqrt(dt)
    drift = rng.normal(0.0, sigma, size=(frames, SUBSTEPS))
    return jitter, drift


def rest_indentation_mm(a_roll: float, variant: str) -> float:
    """The gel's indentation (mm) under a ball pushed at constant speed, its rolling deceleration
    a_roll (m/s^2) felt as depth. The push scenes keep version 3's linear law, 0.25 + 1.2 a_roll.
    The roll_out control (version 4) is logarithmic, 0.25 + 0.3 ln(a_roll / 0.02): a_roll is
    log-uniform there and equal ratios of it change the roll-out alike, so every ratio is felt as
    the same step of depth; the linear law put half the prior within 0.13 mm of depth
    (docs/data-format.md section 5.3)."""
    if variant == "roll_out":
        base, per_log = ROLL_OUT_DEPTH_MM
        return base + per_log * math.log(a_roll / ROLL_OUT_A_ROLL[0])
    return 0.25 + 1.2 * a_roll


class Push:
    """The object's state against the gel while the finger moves along n (`simulate`'s contact
    model): its centre's distance w_obj (m) from the gel face's start, speed v_o, the contact
    point's offset u0 across the gel (mm), the screw's yaw alpha and the rolling angle."""

    def __init__(self, params: dict):
        obj, contact = params["object"], params["contact"]
        self.obj = obj
        self.is_ball = obj["kind"] == "ball"
        if self.is_ball:
            self.decel = obj["a_roll"]
            self.d0 = rest_indentation_mm(obj["a_roll"], params.get("variant", "push"))
        else:
            rolling = obj["mode"] == "roll"
            self.decel = (0.15 if rolling else 1.0) * obj["mu"] * 9.81
            self.d0 = (0.3 + 0.9 * obj["mu"]) * (0.6 if rolling else 1.0)
        self.rolls = self.is_ball or obj["mode"] == "roll"
        self.alpha = 0.0 if self.is_ball else math.radians(obj["yaw0_deg"])
        self.u0 = contact["offset_mm"]
        self.w_obj = (contact["gap_mm"] + near_extent_mm(obj, self.u0, self.alpha)) / 1000.0
        self.v_o = self.roll = 0.0

    def substep(
        self, s_f, v_f, accel, dt: float, jitter: float, drift: float, touching: bool = True
    ) -> None:
        """Advance by one substep of length dt with the finger at s_f (m along n), speed v_f and
        acceleration accel; `jitter` (mm) and `drift` (mm) are this substep's draws. Without
        `touching` (a finger moved off the object, `vtjax.control.world`) the object moves
        freely."""
        obj = self.obj
        self.v_o = max(0.0, self.v_o - self.decel * dt)
        w_prev = self.w_obj
        self.w_obj += self.v_o * dt
        near = near_extent_mm(obj, self.u0, self.alpha) / 1000.0 if touching else 0.0
        d_target = max(0.1, self.d0 + 0.3 * max(accel, 0.0) + jitter) / 1000.0
        if touching and s_f - (self.w_obj - near) > d_target:
            self.w_obj = s_f + near - d_target
            self.v_o = max(self.v_o, v_f)
            self.u0 += drift
            if not self.is_ball and self.alpha != 0.0:
                # Pushed at one end, the screw turns flush (faster on low friction) about
                # its contact point: the nearest surface stays where the finger holds it.
                step = (0.3 / obj["mu"]) * v_f * dt / (obj["length_mm"] / 2000.0)
                self.alpha = math.copysign(max(0.0, abs(self.alpha) - step), self.alpha)
                self.w_obj += near_extent_mm(obj, self.u0, self.alpha) / 1000.0 - near
        if self.rolls:
            self.roll += (self.w_obj - w_prev) / (obj["radius_mm"] / 1000.0)

    def indentation_mm(self, s_f: float, touching: bool = True) -> float:
        """The gel's indentation (mm) with the finger at s_f (0 when not `touching`)."""
        if not touching:
            return 0.0
        near = near_extent_mm(self.obj, self.u0, self.alpha) / 1000.0
        return max(0.0, s_f - (self.w_obj - near)) * 1000.0


SIM_KEYS = ("s_f", "v_f", "w_obj", "pen", "alpha", "roll", "u0")


def record(out: dict, k: int, push: Push, s_f, v_f, touching: bool = True) -> None:
    """Store frame k of `simulate`'s per-frame arrays (`SIM_KEYS`, [T] each) in place."""
    out["s_f"][k], out["v_f"][k], out["w_obj"][k] = s_f, v_f, push.w_obj
    out["pen"][k] = push.indentation_mm(s_f, touching)
    out["alpha"][k], out["roll"][k], out["u0"][k] = push.alpha, push.roll, push.u0


def simulate(params: dict, frames: int, fps: float, rng: np.random.Generator) -> dict:
    """Integrate finger and object with SUBSTEPS per frame; per-frame arrays of the state.

    Contact model (`Push`): the gel indents by pen = finger - object's near surface. While pen
    exceeds the resistance-dependent target (friction for screws, rolling resistance for balls)
    the object is pushed along with the finger; otherwise it slides or rolls freely and
    decelerates (screw: mu g, ball: a_roll). A ball whose finger brakes harder than a_roll
    therefore separates. The finger follows `finger_path`.
    """
    dt = 1.0 / (fps * SUBSTEPS)
    jitter, drift = contact_noise(params, frames, fps, rng)
    path = finger_path(params["motion"], frames, fps)
    push = Push(params)
    out = {k: np.zeros(frames) for k in SIM_KEYS}
    s_f = v_f = 0.0
    for k in range(frames):
        for j in range(SUBSTEPS if k > 0 else 0):  # frame k is the state after (k-1, k]
            s_f, v_f, accel = path[k, j]
            push.substep(s_f, v_f, accel, dt, jitter[k], drift[k, j])
        record(out, k, push, s_f, v_f)
    out["contact"] = out["pen"] >= CONTACT_MM
    return out


def gel_centre_z(params: dict) -> float:
    """Height of the gel centre above the table (m)."""
    obj, contact = params["object"], params["contact"]
    if obj["kind"] == "ball":
        # At the equator, but never so low that the DIGIT housing would touch the table.
        lowest = BODY_HALF[2] * 1000.0 + 0.5
        return max(obj["radius_mm"] + contact["gel_centre_above_equator_mm"], lowest) / 1000.0
    return (contact["gel_bottom_mm"] + GEL_H_MM / 2) / 1000.0


def object_centre_v_mm(params: dict) -> float:
    """Height of the object's centre (ball centre, screw axis) in gel coordinates v (mm)."""
    obj = params["object"]
    return obj["radius_mm"] - gel_centre_z(params) * 1000.0


def encoder_noise(rng: np.random.Generator, frames: int) -> tuple[np.ndarray, np.ndarray]:
    """The TCP readings' encoder noise `[frames, 3]` of the position (m) and the rotation vector
    (rad), drawn in this order after the dynamics."""
    return rng.normal(0.0, 1e-5, size=(frames, 3)), rng.normal(0.0, 1e-4, size=(frames, 3))


def poses(params: dict, sim: dict) -> dict:
    """Noise-free world poses per frame of a simulated state: DIGIT body centre [T, 3], object
    centre [T, 3], object yaw and roll [T], TCP position and rotation vector [T, 3], the axes n,
    u. `sim["lateral"]` [T] (m along u), where present, moves the finger off its start line
    (`vtjax.control.world`; the generator's finger never leaves it, and u0 is then the
    object's offset from the gel centre)."""
    n, u, psi = push_axes(params["axis"], params["direction"])
    frames = len(sim["s_f"])
    z_gel = gel_centre_z(params)
    start = np.array([*params["start"], z_gel])
    body = start + sim["s_f"][:, None] * n
    face = start + BODY_HALF[0] * n
    obj_z = params["object"]["radius_mm"] / 1000.0
    centre = face + sim["w_obj"][:, None] * n + (sim["u0"][:, None] / 1000.0) * u
    if "lateral" in sim:
        body = body + sim["lateral"][:, None] * u
        centre = centre + sim["lateral"][:, None] * u
    centre[:, 2] = obj_z
    # Screw axis direction in the world: u turned by alpha towards n (a ball reports the same).
    axis = np.cos(sim["alpha"])[:, None] * u + np.sin(sim["alpha"])[:, None] * n
    return {
        "body": body,
        "centre": centre,
        "obj_yaw": np.arctan2(axis[:, 1], axis[:, 0]),
        "roll": sim["roll"],
        "tcp": body + np.array([0.0, 0.0, TCP_ABOVE_GEL]),
        "rotvec": np.tile(tool_rotvec(psi), (frames, 1)),
        "n": n,
        "u": u,
    }


def kinematics(params: dict, sim: dict, rng: np.random.Generator) -> dict:
    """World poses per frame (`poses`, without the TCP entries) and the TCP pose actions [T, 6]
    (x, y, z, rotvec) with encoder noise."""
    out = poses(params, sim)
    noise_tcp, noise_rot = encoder_noise(rng, len(sim["s_f"]))
    tcp, rot = out.pop("tcp"), out.pop("rotvec")
    out["actions"] = np.concatenate([tcp + noise_tcp, rot + noise_rot], axis=1)
    return out
