"""Planners and baselines for the push benchmark (docs/control.md, "Planners").

Every planner is told the episode at its start (`begin`) and then asked for one displacement
per frame (`act`); model-predictive planners replan at every frame from what they observed and
execute the first step of their plan. Each draws from a generator seeded with (planner seed,
episode index), so an episode plans the same whatever ran before it.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from vtjax.control import cem, costs, foresight
from vtjax.control import world as world_lib
from vtjax.data.synth import physics

NOMINAL_SPEED = 0.05  # m/s: the middle of the generator's cruise speeds (0.02-0.08 m/s)
TRACKERS = ("model", "true")


@dataclasses.dataclass(frozen=True)
class Goal:
    """An episode's task: move the designated point (the object's centre) to `point` `[3]`
    (m), seen at `pixel` `[2]`; `image` `[S, S, 3]` uint8 shows the object there; `distance_mm`
    is how far along the push it lies from the start."""

    point: np.ndarray
    pixel: np.ndarray
    image: np.ndarray
    distance_mm: float


def max_step(world: world_lib.PushWorld) -> float:
    """The largest displacement per axis and frame the world executes (m)."""
    return world_lib.MAX_SPEED / world.fps


class Random:
    """Uniform random displacements in [-max_step, max_step] per axis."""

    def __init__(self, seed: int = 0):
        self.seed = seed

    def begin(self, world, goal: Goal, index: int, first) -> None:
        self.rng = np.random.default_rng([self.seed, index])
        self.limit = max_step(world)

    def act(self, world, observation) -> tuple[np.ndarray, dict | None]:
        return self.rng.uniform(-self.limit, self.limit, size=2), None


class Scripted:
    """An open-loop straight push along the gel normal at `NOMINAL_SPEED`, for as long as the
    finger needs to close the initial gap to the object and carry it the goal distance."""

    def begin(self, world, goal: Goal, index: int, first) -> None:
        push = world.push
        gap = push.w_obj - physics.near_extent_mm(push.obj, push.u0, push.alpha) / 1000.0
        self.remaining = max(gap - world.s_f, 0.0) + goal.distance_mm / 1000.0
        self.step = NOMINAL_SPEED / world.fps

    def act(self, world, observation) -> tuple[np.ndarray, dict | None]:
        along = min(self.step, self.remaining)
        self.remaining -= along
        return world_lib.push_displacement(world, 1000.0 * along), None


class TrueWorldCEM:
    """CEM with the true world as its model (an upper bound): each candidate is simulated by
    the world's physics with the episode's own dynamics draws (`PushWorld.predict_centres`) and
    scored by the designated point's pixel path (`costs.path_cost`: its distances to the goal
    over the horizon and its motion at the end) plus the prior. Not jitted: the physics is numpy."""

    def __init__(self, settings: cem.Settings, seed: int = 0):
        self.settings, self.seed = settings, seed

    def begin(self, world, goal: Goal, index: int, first) -> None:
        self.rng = np.random.default_rng([self.seed, index])
        self.goal, self.limit = goal, max_step(world)
        self.mean = np.zeros((self.settings.horizon, 2))
        self.previous = np.zeros(2)

    def act(self, world, observation) -> tuple[np.ndarray, dict | None]:
        s = self.settings

        def score(plans):
            centres = world.predict_centres(plans)  # [K, H, 3]
            now = np.broadcast_to(world.object_centre(), (len(plans), 1, 3))
            position = np.moveaxis(world.pixel(np.concatenate([now, centres], axis=1)), 0, -1)
            distance = np.hypot(*np.moveaxis(position[:, 1:] - self.goal.pixel, -1, 0))
            path = costs.path_cost(distance, position, s.final_weight, s.stop_weight)
            prior = costs.prior_cost(plans, self.previous, self.limit, s.magnitude, s.smoothness)
            values = path + prior
            return values, int(np.argmin(values)), None

        result = cem.optimise(score, self.mean, s, self.limit, self.rng)
        self.mean, self.previous = cem.shifted(result.mean), result.plan[0]
        return result.plan[0], None


class ModelCEM:
    """CEM with a trained predictor (`foresight`): every iteration scores the K candidates in
    one jitted vmap of the model's rollout from the last C observations, with the
    designated-pixel (`cost="pixel"`) or goal-image cost plus the prior; executes the first step
    of the cheapest plan. The designated pixel's distribution is carried through the model's
    prediction of each executed step (`tracker="model"`, Finn & Levine's way), or reset to the
    true object centre's pixel at every frame (`tracker="true"`, a perfect tracker)."""

    def __init__(
        self,
        model: foresight.Foresight,
        settings: cem.Settings,
        cost: str = "pixel",
        tracker: str = "model",
        seed: int = 0,
    ):
        if cost not in foresight.COSTS:
            raise ValueError(f"cost {cost!r}: choose one of {foresight.COSTS}")
        if tracker not in TRACKERS:
            raise ValueError(f"tracker {tracker!r}: choose one of {TRACKERS}")
        self.model, self.settings, self.cost, self.tracker, self.seed = (
            model,
            settings,
            cost,
            tracker,
            seed,
        )

    def begin(self, world, goal: Goal, index: int, first) -> None:
        if world.size != self.model.config.data.image_size:
            raise ValueError(
                f"the world renders {world.size} px, the model was trained on "
                f"{self.model.config.data.image_size} px"
            )
        self.rng = np.random.default_rng([self.seed, index])
        self.limit = max_step(world)
        self.mean = np.zeros((self.settings.horizon, 2))
        self.previous = np.zeros(2)
        self.history = [first] * self.model.context_frames
        self.prob = costs.pixel_distribution(world.pixel(world.object_centre()), world.size)
        self.target = {
            "goal": np.asarray(goal.pixel, np.float32),
            "goal_image": goal.image.astype(np.float32) / 255.0,
        }

    def act(self, world, observation) -> tuple[np.ndarray, dict | None]:
        if observation is not self.history[-1]:
            self.history = [*self.history[1:], observation]
        if self.tracker == "true":
            self.prob = costs.pixel_distribution(world.pixel(world.object_centre()), world.size)
        model, s = self.model, self.settings
        reference = world.tactile_ref if model.config.model.condition_imprint else None
        context = foresight.as_context(self.history, reference)
        target = {**self.target, "prob": self.prob}
        weights = {
            "final": np.float32(s.final_weight),
            "stop": np.float32(s.stop_weight),
            "previous": np.asarray(self.previous, np.float32),
            "max_step": np.float32(self.limit),
            "magnitude": np.float32(s.magnitude),
            "smoothness": np.float32(s.smoothness),
        }
        stats = model.stats

        def score(plans):
            values, best, predictions, probs = foresight.jit_score(
                model.params,
                model.config,
                stats.form,
                self.cost,
                stats.mean,
                stats.std,
                context,
                plans.astype(np.float32),
                target,
                weights,
            )
            return np.asarray(values), int(best), (predictions, probs)

        result = cem.optimise(score, self.mean, s, self.limit, self.rng)
        predictions, probs = (np.asarray(x) for x in result.extra)
        self.mean, self.previous = cem.shifted(result.mean), result.plan[0]
        self.prob = probs[0]
        return result.plan[0], {"predictions": predictions, "probs": probs}
