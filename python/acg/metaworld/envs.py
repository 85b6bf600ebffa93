"""Meta-World environments built as LeRobot 0.4.4's `MetaworldEnv` builds them (lerobot/envs/
metaworld.py: `MT1(task, seed=42)`, the first train task, `_freeze_rand_vec = False` so every
`reset(seed=...)` draws new object and goal positions), with the 39-d state observation."""

from __future__ import annotations

import os
import warnings
from typing import Optional

import numpy as np

from .tasks import TASKS

STATE_DIM = 39
ACTION_DIM = 4
# Meta-World's control period: frame_skip 5 x MuJoCo timestep 0.0025 s (80 Hz, LeRobot's render_fps).
CONTROL_DT = 5 * 0.0025


def use_software_gl() -> None:
    """Offscreen rendering on the CPU: OSMesa (Debian's libosmesa6) unless MUJOCO_GL says otherwise.
    Must run before MuJoCo's GL is first used (PyOpenGL reads PYOPENGL_PLATFORM at import)."""
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])


def make_env(task: str, render: bool = False, camera: str = "corner2", size: int = 240):
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}")
    if render:
        use_software_gl()
    import metaworld

    mt1 = metaworld.MT1(task, seed=42)
    kw = dict(render_mode="rgb_array", camera_name=camera, width=size, height=size) if render else {}
    env = mt1.train_classes[task](**kw)
    env.set_task(mt1.train_tasks[0])
    if render and camera == "corner2":
        env.model.cam_pos[2] = [0.75, 0.075, 0.7]  # LeRobot's corner2 position
    env.reset()
    env._freeze_rand_vec = False
    return env


def expert(task: str):
    import metaworld.policies as policies

    return getattr(policies, TASKS[task][1])()


def expert_action(policy, obs: np.ndarray) -> np.ndarray:
    with warnings.catch_warnings():
        # "Constant(s) may be too high. Environments clip response to [-1, 1]": the experts' own note.
        warnings.simplefilter("ignore", UserWarning)
        return np.asarray(policy.get_action(obs), dtype=np.float32)


def ee_position(obs: np.ndarray) -> np.ndarray:
    """The end effector (hand) position: the first three entries of the 39-d observation (m)."""
    return np.asarray(obs[:3], dtype=np.float64)


def reset(env, seed: int) -> np.ndarray:
    obs, _ = env.reset(seed=int(seed))
    return np.asarray(obs, dtype=np.float32)


def step(env, action: np.ndarray):
    """One control step; returns (obs, success)."""
    obs, _r, _term, _trunc, info = env.step(np.asarray(action, dtype=np.float32))
    return np.asarray(obs, dtype=np.float32), bool(info.get("success", 0.0))


def max_steps(env, cap: Optional[int] = None) -> int:
    n = int(env.max_path_length)
    return min(n, cap) if cap else n
