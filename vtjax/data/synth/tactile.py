"""DIGIT-like tactile images: LED-gradient background, imprint height map, three-LED shading.

Rendered directly at size x size: the 20 x 27 mm gel is squashed onto a square image, as resizing
a 640x480 DIGIT frame to a square would (anisotropic millimetres per pixel). Columns run along the
gel's u axis (left to right), rows along v (top row = top of the gel).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from .physics import GEL_H_MM, GEL_W_MM, near_extent_mm, screw_radius_profile

# LED azimuths in the gel plane for the R, G, B channels: the red glow sits upper left, green right,
# blue at the bottom (as in TACTO's real DIGIT background and its 30/150/270 degree lights).
LED_AZIMUTH_DEG = (150.0, 30.0, 270.0)
LED_ELEVATION_DEG = 30.0
CROSSTALK = np.array([[1.0, 0.15, 0.10], [0.10, 1.0, 0.15], [0.15, 0.10, 1.0]], dtype=np.float32)
GEL_BLUR_MM = 0.12  # the elastomer low-passes the imprint
SENSOR_BLUR_PX_256 = 0.8  # lens blur, in pixels of a 256-pixel image
DARKEN = 8.0  # pressed gel darkens slightly
GLOWS = (  # colour, centre (row, col) as fractions, sigma as a fraction
    ((110.0, 10.0, 30.0), (0.35, 0.15), 0.35),
    ((0.0, 70.0, 20.0), (0.45, 0.95), 0.40),
    ((20.0, 10.0, 60.0), (0.95, 0.45), 0.35),
)
TEXTURE_AMPLITUDE_MM = {"nubs": 0.25, "dimples": -0.2, "stripes": 0.15, "checker": 0.15}


def gel_grid(size: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre gel coordinates in mm: u [size] per column, v [size] per row (v up)."""
    centres = (np.arange(size, dtype=np.float32) + 0.5) / size
    return (centres - 0.5) * GEL_W_MM, (0.5 - centres) * GEL_H_MM


def background(size: int, tactile: dict) -> np.ndarray:
    """No-contact DIGIT frame [size, size, 3] float32 (0..255) for one sensor unit."""
    y = ((np.arange(size, dtype=np.float32) + 0.5) / size)[:, None]
    x = ((np.arange(size, dtype=np.float32) + 0.5) / size)[None, :]
    img = np.empty((size, size, 3), dtype=np.float32)
    img[:] = (70.0, 80.0, 85.0)
    for (color, (cy, cx), sigma), (jy, jx), gain in zip(
        GLOWS, tactile["glow_jitter"], tactile["glow_gain"], strict=True
    ):
        glow = np.exp(-((y - cy - jy) ** 2 + (x - cx - jx) ** 2) / (2 * sigma**2))
        img += gain * glow[..., None] * np.asarray(color, dtype=np.float32)
    img *= (1.0 - 0.35 * ((y - 0.5) ** 2 + (x - 0.5) ** 2) / 0.5)[..., None]
    # Fixed-pattern texture of the gel and optics: blurred noise, the same in every frame.
    pattern = np.random.default_rng(tactile["pattern_seed"]).standard_normal((size, size, 3))
    sigma = max(0.5, 3.0 * size / 320)
    pattern = cv2.GaussianBlur(pattern.astype(np.float32), (0, 0), sigma)
    img += 4.0 * pattern / max(float(pattern.std()), 1e-6)
    return img


def fibonacci_sphere(n: int) -> np.ndarray:
    """[n, 3] nearly uniform unit vectors (a Fibonacci lattice): the ball's bump centres."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(1.0 - z * z)
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1).astype(np.float32)


def ball_texture(p: np.ndarray, obj: dict) -> np.ndarray:
    """Texture value in [0, 1] at body-frame unit vectors p [N, 3].

    Shared by both renderers: it is the relief (times TEXTURE_AMPLITUDE_MM) felt by the gel and the
    colour mix seen by the camera, so touch and vision agree on how the ball has turned.
    """
    kind = obj["texture"]
    if kind in ("nubs", "dimples"):
        centres = fibonacci_sphere(obj["n_bumps"])
        spacing = math.sqrt(4 * math.pi / obj["n_bumps"])
        width = (0.35 if kind == "nubs" else 0.5) * spacing
        nearest = np.arccos(np.clip((p @ centres.T).max(axis=1), -1.0, 1.0))
        return np.clip(1.0 - (nearest / width) ** 2, 0.0, 1.0)
    lat = np.arcsin(np.clip(p[:, 2], -1.0, 1.0))
    if kind == "stripes":
        return 0.5 + 0.5 * np.cos(2 * obj["n_bands"] * lat)
    lon = np.arctan2(p[:, 1], p[:, 0])
    return 0.5 + 0.5 * np.tanh(4.0 * np.sin(obj["n_bands"] * lon) * np.sin(obj["n_bands"] * lat))


def rotation_matrix(rotvec) -> np.ndarray:
    """3x3 rotation of an axis-angle vector (OpenCV's Rodrigues formula)."""
    return cv2.Rodrigues(np.asarray(rotvec, dtype=np.float64).reshape(3, 1))[0]


def ball_rotation(obj: dict, roll: float, u_axis: np.ndarray) -> np.ndarray:
    """World-from-body rotation of the ball: its initial pose, then rolled about u by ``roll``."""
    return rotation_matrix(u_axis * roll) @ rotation_matrix(obj["rotation0"])


def ball_height(
    size: int, obj: dict, uc: float, vc: float, pen: float, rot: np.ndarray, axes: tuple
) -> np.ndarray:
    """Imprint depth h [size, size] (mm) of a textured sphere pressed pen mm into the gel.

    rot: world-from-body rotation; axes: world directions (u, v, w) of the gel axes.
    """
    h = np.zeros((size, size), dtype=np.float32)
    radius = obj["radius_mm"]
    reach = math.sqrt(max(2 * radius * (pen + 0.3), 0.0)) + 0.5  # imprint radius incl. relief
    u, v = gel_grid(size)
    cols = np.flatnonzero(np.abs(u - uc) < reach)
    rows = np.flatnonzero(np.abs(v - vc) < reach)
    if pen <= 0 or not len(cols) or not len(rows):
        return h
    du, dv = np.meshgrid(u[cols] - uc, v[rows] - vc)
    rho2 = du**2 + dv**2
    inside = rho2 < radius**2
    depth = np.sqrt(np.maximum(radius**2 - rho2, 0.0))
    # Surface points facing the gel (towards -w), in the ball's body frame.
    world = (
        du[..., None] * axes[0] + dv[..., None] * axes[1] - depth[..., None] * axes[2]
    ) / radius
    body = world.reshape(-1, 3).astype(np.float32) @ rot.astype(np.float32)
    relief = TEXTURE_AMPLITUDE_MM[obj["texture"]] * ball_texture(body, obj).reshape(du.shape)
    gap = (radius - pen) - depth - relief
    h[np.ix_(rows, cols)] = np.where(inside, np.maximum(-gap, 0.0), 0.0)
    return h


def screw_height(
    size: int, obj: dict, u0: float, vc: float, pen: float, alpha: float, roll: float
) -> np.ndarray:
    """Imprint depth h [size, size] (mm) of a threaded screw lying along u, yawed by alpha.

    The thread is a triangle wave along the axis, slanted with v to make a helix; rolling shifts
    its phase by roll / 2 pi, so the threads drift along the axis in the image.
    """
    h = np.zeros((size, size), dtype=np.float32)
    u, v = gel_grid(size)
    reach = obj["head_radius_mm"]
    rows = np.flatnonzero(np.abs(v - vc) < reach)
    if pen <= 0 or not len(rows):
        return h
    outer = screw_radius_profile(u, u0, alpha, obj)  # [size], NaN beyond the screw
    cols = np.flatnonzero(np.isfinite(outer))
    if not len(cols):
        return h
    w_centre = near_extent_mm(obj, u0, alpha) - pen
    w_axis = w_centre + math.tan(alpha) * (u[cols] - u0)
    s = (u[cols] - u0) / math.cos(alpha)
    dv = (v[rows] - vc)[:, None]
    phase = ((s[None, :] + 0.3 * dv) / obj["pitch_mm"] + roll / (2 * math.pi)) % 1.0
    thread = obj["thread_depth_mm"] * (1.0 - np.abs(2.0 * phase - 1.0))  # triangle wave
    is_head = outer[cols] > obj["radius_mm"]
    rr = np.where(is_head[None, :], outer[cols][None, :], obj["radius_mm"] - thread)
    section = np.sqrt(np.maximum(rr**2 - dv**2, 0.0))
    gap = w_axis[None, :] - section
    h[np.ix_(rows, cols)] = np.where(np.abs(dv) < rr, np.maximum(-gap, 0.0), 0.0)
    return h


def shade(h: np.ndarray, gain: float) -> np.ndarray:
    """Colour change [S, S, 3] float32 of three grazing LEDs over the imprint h [S, S] (mm)."""
    size = h.shape[0]
    mm_u, mm_v = GEL_W_MM / size, GEL_H_MM / size
    h = cv2.GaussianBlur(h, (0, 0), sigmaX=GEL_BLUR_MM / mm_u, sigmaY=GEL_BLUR_MM / mm_v)
    # Rows point down while v points up, hence the minus sign of dh/dv.
    dh_drow, dh_dcol = np.gradient(h)
    g_u, g_v = dh_dcol / mm_u, -dh_drow / mm_v
    inv = 1.0 / np.sqrt(g_u**2 + g_v**2 + 1.0)
    elev = math.radians(LED_ELEVATION_DEG)
    out = np.empty((size, size, 3), dtype=np.float32)
    for k, azimuth in enumerate(LED_AZIMUTH_DEG):
        a = math.radians(azimuth)
        lx, ly, lz = math.cos(elev) * math.cos(a), math.cos(elev) * math.sin(a), math.sin(elev)
        out[..., k] = (-g_u * lx - g_v * ly + lz) * inv - lz
    out = gain * (out @ CROSSTALK.T)
    out -= DARKEN * np.clip(h / 0.1, 0.0, 1.0)[..., None]
    return out


def noise_at_size(noise: float, size: int) -> float:
    """Per-pixel noise std of an image of `size` px, `noise` being the std at 256 px.

    Smaller frames are area-downsampled captures: averaging (256 / size)^2 independent pixels
    divides the std by 256 / size, so a 32-px frame carries an eighth of the 256-px noise.
    """
    return noise * min(1.0, size / 256)


def finish(img: np.ndarray, noise: float, rng: np.random.Generator) -> np.ndarray:
    """Sensor blur and per-frame noise (`noise` = std at 256 px), then clip to uint8 [S, S, 3]."""
    size = img.shape[0]
    sigma = SENSOR_BLUR_PX_256 * size / 256
    if sigma >= 0.3:
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    img = img + noise_at_size(noise, size) * rng.standard_normal(img.shape, dtype=np.float32)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def render(
    bg: np.ndarray, h: np.ndarray | None, gain: float, noise: float, rng: np.random.Generator
) -> np.ndarray:
    """One tactile frame: background with LED flicker (+-1%), plus the shaded imprint if any."""
    img = bg * (1.0 + 0.01 * rng.standard_normal(3).astype(np.float32))
    if h is not None and h.any():
        img = img + shade(h, gain)
    return finish(img, noise, rng)
