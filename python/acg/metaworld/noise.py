"""Teleoperation-like corruption of a scripted expert's commands (the failure modes of human
demonstrations the ACG paper names): jitter, jerks, mid-motion pauses, overshoot with correction.

Every mode is a documented parameter of `NoiseModel`, and every random draw comes from one
`numpy.random.Generator` seeded per episode, so a demonstration is reproducible from
(task, episode seed, noise seed). The corruption acts on the position part of a Meta-World action
(`action[:3]`, the end effector's commanded displacement, in [-1, 1]); the gripper (`action[3]`)
is left alone, because a flipped gripper drops the object, which is a different failure from the
incoherent motion the paper is about. Actions are clipped back to [-1, 1], as the env clips them.

The expert stays in the loop: Meta-World's scripted policies read the observation at every step,
so after a jerk, a pause or an overshoot the expert's next commands steer back toward its goal.
That closed-loop recovery *is* the "correction" of an overshoot: the demonstration shows the
motion past the target and the way back, as a human's would.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np


@dataclasses.dataclass(frozen=True)
class NoiseModel:
    """Parameters of the corruption (per control step; Meta-World's control rate is 80 Hz).

    jitter_std      std of i.i.d. Gaussian noise added to every position command (each axis).
    jerk_prob       probability that a jerk starts at a step (when none of the events below is
                    running); a jerk adds a fixed random vector of norm `jerk_scale` (uniform
                    direction) to the command for `jerk_steps` steps.
    jerk_scale      the norm of a jerk's added command.
    jerk_steps      how many steps a jerk lasts.
    pause_prob      probability that a pause starts at a step; during a pause the position command
                    is zero (the arm holds still; jitter still applies, as a hand's tremor does).
    pause_min, pause_max   a pause lasts a uniform integer number of steps in [pause_min, pause_max].
    overshoot_prob  probability that an overshoot starts at a step: the commands are multiplied by
                    `1 + overshoot_gain` for `overshoot_steps` steps (the arm moves past where the
                    expert would have taken it); the expert's own feedback then brings it back.
    overshoot_gain, overshoot_steps   see above.
    seed            the base seed: episode `e`'s generator is seeded with (seed, e).

    `NoiseModel.none()` corrupts nothing; `NoiseModel()` is the setting used for the committed
    demonstrations (docs/metaworld.md)."""

    jitter_std: float = 0.15
    jerk_prob: float = 0.02
    jerk_scale: float = 1.0
    jerk_steps: int = 2
    pause_prob: float = 0.01
    pause_min: int = 4
    pause_max: int = 12
    overshoot_prob: float = 0.02
    overshoot_gain: float = 1.0
    overshoot_steps: int = 6
    seed: int = 0

    def __post_init__(self):
        for name in ("jitter_std", "jerk_scale", "overshoot_gain"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"NoiseModel.{name} = {v!r}: must be finite and >= 0")
        for name in ("jerk_prob", "pause_prob", "overshoot_prob"):
            v = getattr(self, name)
            if not (0.0 <= v <= 1.0):
                raise ValueError(f"NoiseModel.{name} = {v!r}: must be a probability in [0, 1]")
        for name in ("jerk_steps", "pause_min", "pause_max", "overshoot_steps"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"NoiseModel.{name} = {getattr(self, name)!r}: must be >= 1")
        if self.pause_max < self.pause_min:
            raise ValueError(f"NoiseModel.pause_max = {self.pause_max} < pause_min = {self.pause_min}")

    @staticmethod
    def none() -> "NoiseModel":
        return NoiseModel(jitter_std=0.0, jerk_prob=0.0, pause_prob=0.0, overshoot_prob=0.0)

    def episode(self, episode_seed: int) -> "Corruptor":
        """The corruption of one episode (its own generator, seeded with (seed, episode_seed))."""
        return Corruptor(self, np.random.default_rng([int(self.seed), int(episode_seed)]))


class Corruptor:
    """One episode's corruption: call `apply(action)` once per control step, in order."""

    def __init__(self, model: NoiseModel, rng: np.random.Generator):
        self.m = model
        self.rng = rng
        self.event: Optional[str] = None  # "jerk" | "pause" | "overshoot" | None
        self.left = 0
        self.jerk_vec = np.zeros(3)
        self.counts = {"jerk": 0, "pause": 0, "overshoot": 0}
        self.steps = 0

    def _start_event(self) -> None:
        m, r = self.m, self.rng
        # One uniform draw decides which event (if any) starts, so the three probabilities are
        # exactly the per-step start rates when no event is running.
        u = r.random()
        if u < m.jerk_prob:
            d = r.normal(size=3)
            self.jerk_vec = m.jerk_scale * d / max(np.linalg.norm(d), 1e-12)
            self.event, self.left = "jerk", m.jerk_steps
        elif u < m.jerk_prob + m.pause_prob:
            self.event, self.left = "pause", int(r.integers(m.pause_min, m.pause_max + 1))
        elif u < m.jerk_prob + m.pause_prob + m.overshoot_prob:
            self.event, self.left = "overshoot", m.overshoot_steps
        else:
            return
        self.counts[self.event] += 1

    def apply(self, action: np.ndarray) -> np.ndarray:
        """The corrupted command for this step (a new array; `action` is not modified)."""
        a = np.array(action, dtype=np.float64, copy=True)
        self.steps += 1
        if self.event is None:
            self._start_event()
        pos = a[:3]
        if self.event == "jerk":
            pos = pos + self.jerk_vec
        elif self.event == "pause":
            pos = np.zeros(3)
        elif self.event == "overshoot":
            pos = pos * (1.0 + self.m.overshoot_gain)
        if self.event is not None:
            self.left -= 1
            if self.left <= 0:
                self.event = None
        if self.m.jitter_std > 0:
            pos = pos + self.rng.normal(0.0, self.m.jitter_std, size=3)
        a[:3] = pos
        return np.clip(a, -1.0, 1.0).astype(np.asarray(action).dtype)
