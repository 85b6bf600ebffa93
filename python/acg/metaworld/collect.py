"""Demonstrations from Meta-World's scripted experts, corrupted by the teleoperation noise model.

For each task and episode, the expert (metaworld.policies) runs in closed loop from
`reset(seed=DEMO_SEED_BASE + episode)`; its command passes through the episode's `Corruptor` and
the corrupted command is what is executed and recorded (as a teleoperator's command would be). An
episode ends at the benchmark's `info["success"]` or at the env's `max_path_length` (500 steps);
failed episodes are dropped and counted. The same seeds are also run without noise, for the
experts' clean success and smoothness.

Demo seeds start at DEMO_SEED_BASE (10^7), far from the evaluation's seeds (the harness derives
reset seeds from --first-seed below 10^7 and refuses larger ones), so evaluation starts are
held out from the training data.
"""

from __future__ import annotations

import json
import time
from typing import Dict, List, Optional

import numpy as np

from . import envs
from .metrics import atv, jerk_rms, mean_std
from .noise import NoiseModel
from .tasks import TASKS

DEMO_SEED_BASE = 10_000_000


def run_expert_episode(task: str, env, policy, seed: int, noise: Optional[NoiseModel],
                       max_steps: Optional[int] = None):
    """One expert episode. Returns dict(states [N, 39], actions [N, 4] (executed), path [N+1, 3],
    success, steps, events)."""
    obs = envs.reset(env, seed)
    corr = noise.episode(seed) if noise is not None else None
    states, actions, path = [], [], [envs.ee_position(obs)]
    success = False
    for _ in range(envs.max_steps(env, max_steps)):
        a = envs.expert_action(policy, obs)
        if corr is not None:
            a = corr.apply(a)
        states.append(obs)
        actions.append(a)
        obs, success = envs.step(env, a)
        path.append(envs.ee_position(obs))
        if success:
            break
    return {
        "states": np.asarray(states, np.float32),
        "actions": np.asarray(actions, np.float32),
        "path": np.asarray(path),
        "success": success,
        "steps": len(actions),
        "events": dict(corr.counts) if corr is not None else {},
    }


def collect(tasks: List[str], episodes: int, noise: NoiseModel, log=print) -> Dict:
    """Noisy demonstrations of every task (failures dropped) plus the clean and noisy experts'
    statistics. Returns the arrays (`states`, `actions`, `task_index`, `episode_index`,
    `step_index`) and `summary` (per task)."""
    states, actions, task_idx, ep_idx, step_idx = [], [], [], [], []
    summary = {}
    n_ep = 0
    for ti, task in enumerate(tasks):
        env = envs.make_env(task)
        pol = envs.expert(task)
        t0 = time.time()
        rows = {"clean": [], "noisy": []}
        kept = 0
        for e in range(episodes):
            seed = DEMO_SEED_BASE + e
            for kind in ("clean", "noisy"):
                r = run_expert_episode(task, env, pol, seed, None if kind == "clean" else noise)
                rows[kind].append(r)
            r = rows["noisy"][-1]
            if r["success"]:
                states.append(r["states"])
                actions.append(r["actions"])
                task_idx.append(np.full(r["steps"], ti, np.int32))
                ep_idx.append(np.full(r["steps"], n_ep, np.int32))
                step_idx.append(np.arange(r["steps"], dtype=np.int32))
                n_ep += 1
                kept += 1
        s = {"episodes": episodes, "kept": kept, "dropped": episodes - kept}
        for kind, rs in rows.items():
            s[kind] = {
                "success_rate": float(np.mean([r["success"] for r in rs])),
                "steps": mean_std([r["steps"] for r in rs]),
                "jerk_rms": mean_std([jerk_rms(r["path"], envs.CONTROL_DT) for r in rs]),
                "atv": mean_std([atv(r["path"], envs.CONTROL_DT) for r in rs]),
                # the same metrics of the commands themselves (position part, per control step)
                "cmd_jerk_rms": mean_std([jerk_rms(r["actions"][:, :3], 1.0) for r in rs if r["steps"] >= 4]),
                "cmd_atv": mean_std([atv(r["actions"][:, :3], 1.0) for r in rs if r["steps"] >= 2]),
            }
        s["noise_events"] = {k: int(sum(r["events"].get(k, 0) for r in rows["noisy"]))
                             for k in ("jerk", "pause", "overshoot")}
        summary[task] = s
        log(f"{task:<20} clean {s['clean']['success_rate']:.0%} (jerk {s['clean']['jerk_rms']['mean']:.0f}, "
            f"cmd {s['clean']['cmd_jerk_rms']['mean']:.2f})  noisy {s['noisy']['success_rate']:.0%} "
            f"(jerk {s['noisy']['jerk_rms']['mean']:.0f}, cmd {s['noisy']['cmd_jerk_rms']['mean']:.2f})  "
            f"kept {kept}/{episodes}  {time.time() - t0:.1f} s")
    cat = (lambda xs, d: np.concatenate(xs) if xs else np.zeros(d, np.float32))
    return {
        "states": cat(states, (0, envs.STATE_DIM)),
        "actions": cat(actions, (0, envs.ACTION_DIM)),
        "task_index": cat(task_idx, (0,)).astype(np.int32),
        "episode_index": cat(ep_idx, (0,)).astype(np.int32),
        "step_index": cat(step_idx, (0,)).astype(np.int32),
        "tasks": list(tasks),
        "summary": summary,
    }


def save(demos: Dict, path: str, noise: NoiseModel) -> None:
    """An .npz with the arrays, and the summary + noise parameters as JSON inside (`meta`)."""
    import dataclasses

    meta = {"tasks": demos["tasks"], "summary": demos["summary"], "noise": dataclasses.asdict(noise),
            "demo_seed_base": DEMO_SEED_BASE}
    np.savez_compressed(path, states=demos["states"], actions=demos["actions"],
                        task_index=demos["task_index"], episode_index=demos["episode_index"],
                        step_index=demos["step_index"], meta=np.frombuffer(json.dumps(meta).encode(), np.uint8))


def load(path: str) -> Dict:
    z = np.load(path)
    d = {k: z[k] for k in ("states", "actions", "task_index", "episode_index", "step_index")}
    d["meta"] = json.loads(bytes(z["meta"]).decode())
    return d
