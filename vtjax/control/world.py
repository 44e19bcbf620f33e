"""A push world that can be stepped: the synthetic generator's physics and renderers, driven by
commanded finger displacements instead of a recorded motion profile (docs/control.md).

A world is one trial of the generator: `PushWorld.reset` draws its parameters, random streams,
camera framing and first frames exactly as `vtjax.data.synth.generate_trial` does for trial
`index` of dataset `seed`; `step` moves the finger by a planar displacement over one frame.
Within a frame the finger moves at constant velocity over `synth.physics.SUBSTEPS` substeps,
the object follows the generator's contact model (`synth.physics.Push`), and the frame is
rendered with the generator's renderers and noise streams. `follow` takes a substep path
along the push instead; fed the generator's own path (`synth.physics.finger_path`) it gives
the recorded trial bit for bit.

Beyond the generator's straight pushes the finger may move across the push direction n too
(the tool's yaw stays): the gel then slides across the object, which it pushes only with its
face (`touching`); the sides of the DIGIT and its bracket pass through objects. Commands are
clipped to `MAX_SPEED` per axis and to the workspace (`synth.physics.WORKSPACE_X`,
`WORKSPACE_Y`, for the DIGIT's centre), and `Clip` reports what was clipped.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np

from vtjax.data import synth
from vtjax.data.synth import physics, tactile

MAX_SPEED = 0.15  # m/s per axis: above every finger speed of the generated trials (0.144)
WORKSPACE = (physics.WORKSPACE_X, physics.WORKSPACE_Y)  # of the DIGIT's centre, m


@dataclasses.dataclass(frozen=True)
class Observation:
    """What the robot sees: vision and tactile frames `[S, S, 3]` uint8 and the TCP pose `[6]`
    (x, y, z in m, rotation vector in rad) with the generator's encoder noise."""

    vision: np.ndarray
    tactile: np.ndarray
    pose: np.ndarray


@dataclasses.dataclass(frozen=True)
class State:
    """The true state after a frame: object centre `[3]` (m) and yaw (rad), whether the gel is
    in contact (indented by at least `synth.physics.CONTACT_MM`), the indentation (mm) and the
    DIGIT's centre `[3]` (m)."""

    object_centre: np.ndarray
    object_yaw: float
    contact: bool
    indentation_mm: float
    finger: np.ndarray


@dataclasses.dataclass(frozen=True)
class Clip:
    """A step's command `[2]` (m in x, y) and what was executed; `clipped` names the limits
    that cut it ("speed", "workspace"), empty when none did."""

    requested: np.ndarray
    executed: np.ndarray
    clipped: tuple[str, ...]


def draw_trial(objects: str, seed: int, index: int) -> tuple[str, str, int]:
    """(kind, axis, direction) of episode `index` from the object mix `objects`
    (`synth.OBJECT_MIXES`): the kind in the mix's proportions, the push direction uniform over
    the mix's directions; from its own seed, so episodes do not depend on each other."""
    if objects not in synth.OBJECT_MIXES:
        raise ValueError(f"objects must be one of {sorted(synth.OBJECT_MIXES)}, not {objects!r}")
    rng = np.random.default_rng([seed, index, 0xC0])
    mix = synth.OBJECT_MIXES[objects]
    weights = np.array(list(mix.values()), dtype=np.float64)
    kind = list(mix)[rng.choice(len(mix), p=weights / weights.sum())]
    directions = synth.X_PUSHES if objects in synth.VARIANT_OF else physics.DIRECTIONS
    axis, direction = directions[rng.integers(len(directions))]
    return kind, axis, direction


class PushWorld:
    """One steppable trial at `size` px (`reset`, then `step` or `follow` up to `frames` - 1
    times). `objects` is the generator's object mix (its scene variant follows from it),
    `framing` its camera framing; `noise=False` renders without pixel noise or LED flicker."""

    def __init__(
        self,
        objects: str = "screw",
        size: int = 64,
        frames: int = 40,
        fps: float = 20.0,
        framing: str = "interaction",
        noise: bool = True,
    ):
        if framing not in physics.FRAMINGS:
            raise ValueError(f"framing must be one of {physics.FRAMINGS}, not {framing!r}")
        self.objects, self.size, self.frames, self.fps = objects, size, frames, fps
        self.framing, self.noise = framing, noise
        self.variant = synth.VARIANT_OF.get(objects, "push")
        self.dt = 1.0 / (fps * physics.SUBSTEPS)

    # ----------------------------------------------------------------------------------------
    # Episodes

    def reset(
        self,
        seed: int,
        index: int = 0,
        trial: tuple[str, str, int] | None = None,
        overrides: dict | None = None,
    ) -> Observation:
        """Start trial `index` of dataset `seed`: `trial` = (kind, axis, direction) as in the
        dataset's plan (`synth.trial_plan`), or drawn by `draw_trial`. Returns frame 0."""
        kind, axis, direction = trial or draw_trial(self.objects, seed, index)
        streams = [np.random.default_rng(s) for s in synth.trial_streams(seed, index)]
        params = physics.sample_params(
            streams[0],
            kind,
            axis,
            direction,
            self.frames,
            framing=self.framing,
            variant=self.variant,
            fps=self.fps,
        )
        if overrides:
            params = synth.merge(params, overrides)
        self.params = params
        self._axes = physics.push_axes(params["axis"], params["direction"])[:2]
        # The dynamics stream's draws in the generator's order: contact noise, then encoder noise.
        self.jitter, self.drift = physics.contact_noise(params, self.frames, self.fps, streams[1])
        self.encoder = physics.encoder_noise(streams[1], self.frames)
        self.t_rng, self.v_rng = (
            (streams[2], streams[3]) if self.noise else (synth.NoNoise(), synth.NoNoise())
        )
        self.background = tactile.background(self.size, params["tactile"])
        t_params = params["tactile"]
        self.tactile_ref = tactile.render(
            self.background, None, t_params["gain"], t_params["noise"], self.t_rng
        )
        self.view = synth.vision_view(params, self.size)
        self.push = physics.Push(params)
        self.sim = {key: np.zeros(self.frames) for key in physics.SIM_KEYS}
        self.sim["lateral"] = np.zeros(self.frames)
        self.sim["contact"] = np.zeros(self.frames, dtype=bool)
        self.k, self.s_f, self.v_f, self.lateral = 0, 0.0, 0.0, 0.0
        self._record(touching=True)
        return self._observe()

    @property
    def steps_left(self) -> int:
        return self.frames - 1 - self.k

    def step(self, displacement) -> tuple[Observation, State, Clip]:
        """Move the DIGIT by `displacement` `[2]` (m in world x, y) over one frame, clipped to
        `MAX_SPEED` and the workspace; the next observation, the true state and the clipping."""
        clip = self.clip(displacement)
        return (
            *self._advance(self._uniform_path(clip.executed, self.s_f, self.v_f, self.lateral)),
            clip,
        )

    def _uniform_path(self, executed, s_f: float, v_f: float, lateral: float) -> list[tuple]:
        """The substeps (s_f, v_f, accel, lateral) of a frame at constant velocity moving the
        finger by `executed` `[2]` (m), with the frame's mean acceleration."""
        n, u = self.axes
        along, across = float(executed @ n[:2]), float(executed @ u[:2])
        v_new = along * self.fps
        accel = (v_new - v_f) * self.fps
        fractions = np.arange(1, physics.SUBSTEPS + 1) / physics.SUBSTEPS
        return [(s_f + along * f, v_new, accel, lateral + across * f) for f in fractions]

    def predict_centres(self, plans) -> np.ndarray:
        """The true world as a model: object centres `[K, H, 3]` (m) after each step of plans
        `[K, H, 2]` from the current state, each command clipped as `step` clips it, with the
        episode's own dynamics draws; physics only (nothing rendered), the world unchanged."""
        plans = np.asarray(plans, dtype=np.float64)
        n, u = self.axes
        limit = MAX_SPEED / self.fps
        lo, hi = np.array([w[0] for w in WORKSPACE]), np.array([w[1] for w in WORKSPACE])
        start = self.finger()[:2] - self.s_f * n[:2] - self.lateral * u[:2]
        out = np.zeros((*plans.shape[:2], 3))
        for i, plan in enumerate(plans):
            push = copy.copy(self.push)
            s_f, v_f, lateral = self.s_f, self.v_f, self.lateral
            for h, command in enumerate(plan[: self.steps_left]):
                here = start + s_f * n[:2] + lateral * u[:2]
                executed = np.clip(here + np.clip(command, -limit, limit), lo, hi) - here
                path = self._uniform_path(executed, s_f, v_f, lateral)
                self._move(push, self.k + 1 + h, path, lateral)
                s_f, v_f, _, lateral = path[-1]
                out[i, h] = self._centre(push, lateral)
            out[i, len(plan[: self.steps_left]) :] = out[i, len(plan[: self.steps_left]) - 1]
        return out

    def _centre(self, push: physics.Push, lateral: float) -> np.ndarray:
        """The object centre `[3]` of a contact state, as `synth.physics.poses` places it."""
        n, u = self.axes
        face = np.array([*self.params["start"], 0.0]) + physics.BODY_HALF[0] * n
        centre = face + push.w_obj * n + (push.u0 / 1000.0) * u + lateral * u
        centre[2] = self.params["object"]["radius_mm"] / 1000.0
        return centre

    def follow(self, path) -> tuple[Observation, State]:
        """Move the finger along the push through one frame's substeps `[SUBSTEPS, 3]` of
        (distance along n from the start, speed, acceleration), as `synth.physics.finger_path`
        gives them; not clipped."""
        return self._advance([(s, v, a, self.lateral) for s, v, a in np.asarray(path)])

    # ----------------------------------------------------------------------------------------
    # Geometry

    @property
    def axes(self) -> tuple[np.ndarray, np.ndarray]:
        """The push direction n and the gel's horizontal axis u, `[3]` each."""
        return self._axes

    def finger(self) -> np.ndarray:
        """The DIGIT's centre `[3]` now (m)."""
        return self.poses()["body"][self.k]

    def clip(self, displacement) -> Clip:
        """The command `[2]` cut to `MAX_SPEED` per axis, then to the workspace."""
        requested = np.asarray(displacement, dtype=np.float64).reshape(2)
        limit = MAX_SPEED / self.fps
        executed = np.clip(requested, -limit, limit)
        clipped = ("speed",) if np.any(executed != requested) else ()
        here = self.finger()[:2]
        lo, hi = np.array([w[0] for w in WORKSPACE]), np.array([w[1] for w in WORKSPACE])
        inside = np.clip(here + executed, lo, hi) - here
        if np.any(np.abs(inside - executed) > 1e-12):
            clipped += ("workspace",)
            executed = inside
        return Clip(requested, executed, clipped)

    def poses(self) -> dict:
        """`synth.physics.poses` of every frame so far (later frames hold zeros)."""
        return physics.poses(self.params, self.sim)

    @staticmethod
    def touching(push: physics.Push, s_f: float) -> bool:
        """Whether the gel face at s_f can touch the object of `push`: the face has not passed
        the object's centre, and the object lies across the face (a ball's centre within the
        housing's half width, a screw crossing the gel)."""
        if s_f >= push.w_obj:
            return False
        if push.is_ball:
            return abs(push.u0) <= physics.BODY_HALF[1] * 1000.0
        profile = physics.screw_radius_profile(physics.U_SAMPLES, push.u0, push.alpha, push.obj)
        return bool(np.isfinite(profile).any())

    def pixel(self, point) -> np.ndarray:
        """Image position `[2]` (row, col) of a world point `[3]` at the output size, in pixel
        units with pixel (i, j)'s centre at (i, j)."""
        camera = self.view[0]
        rows, cols, _ = camera.project(np.asarray(point, dtype=np.float64))
        scale = self.size / camera.n
        return np.array([rows * scale - 0.5, cols * scale - 0.5])

    def object_centre(self) -> np.ndarray:
        return self.poses()["centre"][self.k]

    def goal_point(self, distance_mm: float) -> np.ndarray:
        """The object centre `[3]` moved `distance_mm` further along the push; ValueError when
        that lies outside the workspace."""
        n, _ = self.axes
        goal = self.object_centre() + n * distance_mm / 1000.0
        for value, (lo, hi), name in zip(goal[:2], WORKSPACE, "xy", strict=True):
            if not lo <= value <= hi:
                raise ValueError(
                    f"a goal {distance_mm:g} mm along the push lies at {name} = {value:.3f} m, "
                    f"outside the workspace {name} {lo:g}..{hi:g} m"
                )
        return goal

    def goal_room_mm(self) -> float:
        """How far (mm) the object centre can move along the push within the workspace."""
        n, _ = self.axes
        centre = self.object_centre()
        axis = 0 if self.params["axis"] == "x" else 1
        lo, hi = WORKSPACE[axis]
        edge = hi if n[axis] > 0 else lo
        return abs(edge - centre[axis]) * 1000.0

    def goal_image(self, goal) -> np.ndarray:
        """Vision frame `[S, S, 3]` uint8, noise-free, of the object moved to `goal` `[3]` with
        the gel just touching it (a ball rolled by the distance), the rest as now."""
        n, _ = self.axes
        kin = {
            key: value.copy() if isinstance(value, np.ndarray) else value
            for key, value in self.poses().items()
        }
        k, obj = self.k, self.params["object"]
        moved = goal - kin["centre"][k]
        kin["centre"][k] = goal
        near = physics.near_extent_mm(obj, self.push.u0, self.push.alpha) / 1000.0
        kin["body"][k] = goal - n * (near + physics.BODY_HALF[0])
        kin["body"][k][2] = kin["body"][0][2]
        if obj["kind"] == "ball":
            kin["roll"] = kin["roll"].copy()
            kin["roll"][k] += float(moved @ n) / (obj["radius_mm"] / 1000.0)
        image, _ = synth.vision_frame(self.view, self.params, kin, k, synth.NoNoise())
        return image

    # ----------------------------------------------------------------------------------------
    # Internals

    def _move(self, push: physics.Push, k: int, path, lateral: float) -> bool:
        """Advance `push` through frame k's substeps (s_f, v_f, accel, lateral) from the finger's
        `lateral` offset; whether the gel face touched the object at the last substep."""
        touching = True
        for j, (s_f, v_f, accel, offset) in enumerate(path):
            push.u0 -= (offset - lateral) * 1000.0  # the gel slides across the object
            lateral = offset
            touching = self.touching(push, s_f)
            push.substep(s_f, v_f, accel, self.dt, self.jitter[k], self.drift[k, j], touching)
        return touching

    def _advance(self, path) -> tuple[Observation, State]:
        if self.k >= self.frames - 1:
            raise ValueError(
                f"the episode has used its {self.frames - 1} steps; reset() or make the world "
                "with more frames"
            )
        self.k += 1
        touching = self._move(self.push, self.k, path, self.lateral)
        self.s_f, self.v_f, _, self.lateral = path[-1]
        self._record(touching)
        return self._observe(), self.state()

    def _record(self, touching: bool) -> None:
        k = self.k
        physics.record(self.sim, k, self.push, self.s_f, self.v_f, touching)
        self.sim["lateral"][k] = self.lateral
        self.sim["contact"][k] = self.sim["pen"][k] >= physics.CONTACT_MM

    def state(self) -> State:
        kin, k = self.poses(), self.k
        return State(
            kin["centre"][k].copy(),
            float(kin["obj_yaw"][k]),
            bool(self.sim["contact"][k]),
            float(self.sim["pen"][k]),
            kin["body"][k].copy(),
        )

    def _observe(self) -> Observation:
        kin, k = self.poses(), self.k
        touch = synth.tactile_frame(
            self.background, self.params, self.sim, kin, self.size, k, self.t_rng
        )
        image, _ = synth.vision_frame(self.view, self.params, kin, k, self.v_rng)
        noise_tcp, noise_rot = self.encoder
        pose = np.concatenate([kin["tcp"][k] + noise_tcp[k], kin["rotvec"][k] + noise_rot[k]])
        return Observation(image, touch, pose)


def push_displacement(world: PushWorld, along_mm: float, across_mm: float = 0.0) -> np.ndarray:
    """The world displacement `[2]` (m) of `along_mm` along the push and `across_mm` across."""
    n, u = world.axes
    return (n[:2] * along_mm + u[:2] * across_mm) / 1000.0
