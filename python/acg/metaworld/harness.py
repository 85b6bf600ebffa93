"""`python -m acg.metaworld eval`: closed-loop rollouts of a committed model with acg in the loop.

Seeds: seed s, episode e resets the env with `reset(seed = s * 10000 + e)` (s <= 999, e < 10000,
so every evaluation start is below collect.DEMO_SEED_BASE = 10^7, the demonstrations' range), and
chunk c of that episode samples its initial noise with seed `(s * 10000 + e) * 1000 + c`: every
method sees the same starts and the same noise draws (common random numbers).

Methods (names for --methods; each is one guidance of the engine, see the README's table):
  vanilla, acg (--scale, default 3; --blocks, default the model's), acg-tuned (ACG at the scale
  with the best success on --tune-seeds, which must not overlap the reported seeds; ties: lower
  JerkRMS), incoherent, ensemble (n = 2), cfg (--cfg-scale; the unconditional input is the
  model's "no instruction" task embedding), wng (--scale, sigma 1), smooth-action (sigma 1),
  smooth-feature (sigma 1, --blocks), selfgad and acg+selfgad (receding horizon only: the
  previous chunk is the prior with h = K = --execute, beta 0.7; need K < T).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from typing import Dict, List, Optional

import numpy as np

from . import envs
from .metrics import atv, jerk_rms, mean_std
from .tasks import GROUPS, QUICK_TASKS, group_of, parse_tasks

METHODS = ["vanilla", "acg", "acg-tuned", "incoherent", "ensemble", "cfg", "wng", "smooth-action",
           "smooth-feature", "selfgad", "acg+selfgad"]
TUNE_SCALES = [1.5, 2.0, 3.0, 4.0, 5.0]
SEED_STRIDE = 10000
VIDEO_STRIDE = 6  # control steps per GIF frame (75 ms, played in real time)
VIDEO_SIZE = 200


def add_eval_args(p) -> None:
    p.add_argument("--model", required=True, help="a folder written by tools/train_metaworld.py")
    p.add_argument("--tasks", default=None, help="T1,T2,… or all (default: all; --quick: 3 tasks)")
    p.add_argument("--methods", default="vanilla,acg")
    p.add_argument("--episodes", type=int, default=None, help="per task, method and seed (default 30; --quick 5)")
    p.add_argument("--seeds", type=int, default=None, help="default 3; --quick 2")
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--execute", type=int, default=None, help="actions executed per chunk, 1..T (default T)")
    p.add_argument("--scale", type=float, default=None, help="ACG / WNG scale (default 3)")
    p.add_argument("--cfg-scale", type=float, default=1.5)
    p.add_argument("--blocks", default=None, help="ACG blocks, e.g. 7,9,11 (default: the model's)")
    p.add_argument("--tune-seeds", default="900,901", help="seeds of acg-tuned's scale sweep")
    p.add_argument("--tune-episodes", type=int, default=None, help="episodes per task and seed of the sweep")
    p.add_argument("--max-steps", type=int, default=None, help="cap on an episode's steps (default the env's 500)")
    p.add_argument("--device", choices=("cpu", "gpu"), default="cpu")
    p.add_argument("--json", default=None, help="OUT.jsonl: one line per (task, method, seed)")
    p.add_argument("--plot", default=None, help="OUT.png: success and JerkRMS per method")
    p.add_argument("--video", default=None, help="OUT.gif: vanilla and ACG side by side (first task, episode 0)")
    p.add_argument("--quick", action="store_true", help="3 tasks, 5 episodes, 2 seeds")
    p.add_argument("--no-progress", action="store_true")


@dataclasses.dataclass
class Method:
    name: str
    guidance: str
    kw: dict
    selfgad: bool = False


def parse_methods(spec: str) -> List[str]:
    names = [m.strip() for m in spec.split(",") if m.strip()]
    if not names:
        raise ValueError("--methods: empty list")
    for m in names:
        if m not in METHODS:
            raise ValueError(f"--methods: unknown method {m!r} (known: {', '.join(METHODS)})")
    if len(set(names)) != len(names):
        raise ValueError(f"--methods: a method is listed twice in {spec!r}")
    return names


def make_method(name: str, scale: float, blocks: List[int], cfg_scale: float) -> Method:
    g = {"acg-tuned": "acg", "selfgad": "vanilla", "acg+selfgad": "acg"}.get(name, name)
    kw: dict = {}
    if g in ("acg", "wng"):
        kw.update(scale=scale, blocks=blocks)
    if g == "incoherent":
        kw.update(blocks=blocks)
    if g == "cfg":
        kw.update(scale=cfg_scale)
    if g == "ensemble":
        kw.update(n=2)
    if g in ("wng", "smooth-action", "smooth-feature"):
        kw.update(sigma=1.0)
    if g == "smooth-feature":
        kw.update(blocks=blocks)
    return Method(name, g, kw, selfgad=name.endswith("selfgad"))


class Progress:
    def __init__(self, total: int, enabled: bool):
        self.total, self.done, self.enabled, self.t0 = total, 0, enabled, time.time()

    def step(self, label: str) -> None:
        self.done += 1
        if not self.enabled:
            return
        f = self.done / max(self.total, 1)
        bar = "#" * int(30 * f) + "." * (30 - int(30 * f))
        el = time.time() - self.t0
        eta = el / f - el if f > 0 else 0
        sys.stderr.write(f"\r[{bar}] {self.done}/{self.total} episodes  {el:5.0f} s, ~{eta:4.0f} s left  {label[:40]:<40}")
        if self.done == self.total:
            sys.stderr.write("\n")
        sys.stderr.flush()


def run_episode(model, env, task: str, method: Method, reset_seed: int, execute: int, max_steps: Optional[int],
                frames: Optional[list] = None) -> Dict:
    obs = envs.reset(env, reset_seed)
    path = [envs.ee_position(obs)]
    T = model.horizon
    steps, chunk_i, success = 0, 0, False
    lat: List[float] = []
    prev: Optional[np.ndarray] = None
    limit = envs.max_steps(env, max_steps)
    while steps < limit and not success:
        kw = dict(method.kw)
        if method.selfgad and prev is not None:
            kw.update(prior=prev, prior_offset=execute, prior_beta=0.7)
        t0 = time.perf_counter()
        chunk = model.sample(obs, task, method.guidance, seed=reset_seed * 1000 + chunk_i, **kw)
        lat.append((time.perf_counter() - t0) * 1e3)
        if not np.all(np.isfinite(chunk)):
            raise ValueError(f"{task}, {method.name}: non-finite actions in chunk {chunk_i}")
        prev = chunk
        chunk_i += 1
        for j in range(min(execute, T)):
            obs, success = envs.step(env, np.clip(chunk[j], -1.0, 1.0))
            path.append(envs.ee_position(obs))
            steps += 1
            if frames is not None and steps % VIDEO_STRIDE == 0:
                frames.append(env.render())
            if success or steps >= limit:
                break
    p = np.asarray(path)
    return {"success": success, "steps": steps, "jerk_rms": jerk_rms(p, envs.CONTROL_DT) if len(p) >= 4 else 0.0,
            "atv": atv(p, envs.CONTROL_DT), "ms": lat}


def evaluate(model, tasks, methods: List[Method], seeds: List[int], episodes: int, execute: int,
             max_steps: Optional[int], progress: Progress) -> List[Dict]:
    rows = []
    for task in tasks:
        env = envs.make_env(task)
        for m in methods:
            for s in seeds:
                eps = []
                for e in range(episodes):
                    eps.append(run_episode(model, env, task, m, s * SEED_STRIDE + e, execute, max_steps))
                    progress.step(f"{task} {m.name} seed {s}")
                ms = [x for r in eps for x in r["ms"]]
                rows.append({
                    "task": task, "group": group_of(task), "method": m.name, "seed": s, "episodes": episodes,
                    "success_rate": float(np.mean([r["success"] for r in eps])),
                    "jerk_rms": float(np.mean([r["jerk_rms"] for r in eps])),
                    "atv": float(np.mean([r["atv"] for r in eps])),
                    "ms_per_chunk": float(np.median(ms)) if ms else float("nan"),
                    "steps": float(np.mean([r["steps"] for r in eps])),
                    "guidance": m.guidance, **{k: v for k, v in m.kw.items()},
                    "execute": execute,
                })
    return rows


def summarize(rows: List[Dict], methods: List[str], tasks: List[str], seeds: List[int]) -> str:
    """Per task, per difficulty group and overall: success mean ± std over seeds (the group's and
    overall's per-seed value is the mean over their tasks), JerkRMS, ATV, ms per chunk."""
    by = {(r["task"], r["method"], r["seed"]): r for r in rows}
    out = []

    def line(label, m, sel):
        vals = {k: [] for k in ("success_rate", "jerk_rms", "atv", "ms_per_chunk")}
        for s in seeds:
            rs = [by[(t, m, s)] for t in sel if (t, m, s) in by]
            if rs:
                for k in vals:
                    vals[k].append(float(np.mean([r[k] for r in rs])))
        sr, j, a, ms = (mean_std(vals[k]) for k in ("success_rate", "jerk_rms", "atv", "ms_per_chunk"))
        return (f"{label:<20} {m:<14} {100 * sr['mean']:6.1f} ± {100 * sr['std']:4.1f}   "
                f"{j['mean']:8.1f} ± {j['std']:6.1f}   {a['mean']:6.3f}   {ms['mean']:7.2f}")

    hdr = f"{'':<20} {'method':<14} {'success %':>14}   {'JerkRMS m/s³':>17}   {'ATV m/s':>6}   {'ms/chunk':>7}"
    out.append("per task (mean ± std over seeds)")
    out.append(hdr)
    for t in tasks:
        for m in methods:
            out.append(line(t, m, [t]))
    out.append("")
    out.append("per difficulty group (per seed: mean over the group's tasks; then mean ± std over seeds)")
    out.append(hdr)
    for g in GROUPS:
        sel = [t for t in tasks if group_of(t) == g]
        if sel:
            for m in methods:
                out.append(line(f"{g} ({len(sel)})", m, sel))
    for m in methods:
        out.append(line(f"all ({len(tasks)})", m, tasks))
    return "\n".join(out)


def plot(rows, methods, tasks, seeds, path, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(2 + 1.1 * len(methods) * 2, 4))
    for i, (k, lab, mul) in enumerate((("success_rate", "success (%)", 100.0), ("jerk_rms", "JerkRMS (m/s³)", 1.0))):
        means, stds = [], []
        for m in methods:
            per_seed = [np.mean([r[k] for r in rows if r["method"] == m and r["seed"] == s]) for s in seeds]
            st = mean_std(per_seed)
            means.append(mul * st["mean"])
            stds.append(mul * st["std"])
        ax[i].bar(range(len(methods)), means, yerr=stds, capsize=4, color="#4c72b0")
        ax[i].set_xticks(range(len(methods)), methods, rotation=30, ha="right")
        ax[i].set_ylabel(lab)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)


def video(model, task, methods: List[Method], seed: int, execute: int, max_steps, path: str) -> None:
    import imageio

    env = envs.make_env(task, render=True, size=VIDEO_SIZE)
    clips = []
    for m in methods:
        frames: list = []
        r = run_episode(model, env, task, m, seed * SEED_STRIDE, execute, max_steps, frames=frames)
        clips.append((m.name, r["success"], frames))
    env.close()
    n = max(len(c[2]) for c in clips)
    out = []
    for i in range(n):
        row = [np.flip(c[2][min(i, len(c[2]) - 1)], (0, 1)) for c in clips]  # corner2 renders flipped
        out.append(np.concatenate(row, axis=1))
    tmp = path + ".tmp.gif"
    imageio.mimsave(tmp, out, duration=VIDEO_STRIDE * envs.CONTROL_DT * 1000, loop=0)  # ms per frame: real time
    os.replace(tmp, path)
    print("video: " + ", ".join(f"{c[0]} {'success' if c[1] else 'failure'}" for c in clips), file=sys.stderr)


def _check_out(path: Optional[str], what: str) -> None:
    if path is None:
        return
    d = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(d):
        raise ValueError(f"{what} {path}: folder {d} does not exist")


def run_eval(a) -> int:
    from .models import MetaworldModel

    tasks = parse_tasks(a.tasks if a.tasks else (",".join(QUICK_TASKS) if a.quick else "all"))
    names = parse_methods(a.methods)
    episodes = a.episodes if a.episodes is not None else (5 if a.quick else 30)
    nseeds = a.seeds if a.seeds is not None else (2 if a.quick else 3)
    if not 1 <= episodes < SEED_STRIDE:
        raise ValueError(f"--episodes {episodes}: must be in 1..{SEED_STRIDE - 1}")
    if nseeds < 1 or a.first_seed < 0 or a.first_seed + nseeds > 1000:
        raise ValueError(f"--seeds {nseeds} --first-seed {a.first_seed}: seeds must lie in 0..999")
    seeds = list(range(a.first_seed, a.first_seed + nseeds))
    tune_seeds = [int(x) for x in a.tune_seeds.split(",") if x.strip()]
    if "acg-tuned" in names:
        if not tune_seeds or any(not 0 <= s < 1000 for s in tune_seeds):
            raise ValueError(f"--tune-seeds {a.tune_seeds!r}: seeds in 0..999")
        if set(tune_seeds) & set(seeds):
            raise ValueError(f"--tune-seeds {sorted(set(tune_seeds) & set(seeds))} overlap the reported seeds "
                             f"{seeds[0]}..{seeds[-1]}: tuning must use other seeds")
    for p, w in ((a.json, "--json"), (a.plot, "--plot"), (a.video, "--video")):
        _check_out(p, w)
    model = MetaworldModel(a.model, device=a.device)
    for t in tasks:
        model.task_row(t)
    T = model.horizon
    execute = a.execute if a.execute is not None else T
    if not 1 <= execute <= T:
        raise ValueError(f"--execute {execute}: must be in 1..{T} (the model's horizon T = {T})")
    if execute == T and any(n.endswith("selfgad") for n in names):
        raise ValueError(f"--methods selfgad / acg+selfgad need receding horizon: --execute K < T = {T}")
    blocks = [int(b) for b in a.blocks.split(",")] if a.blocks else model.default_blocks
    for b in blocks:
        if b not in model.self_attention_blocks:
            raise ValueError(f"--blocks: {b} is not a self-attention block of the model "
                             f"({model.self_attention_blocks})")
    scale = a.scale if a.scale is not None else 3.0
    if not np.isfinite(scale):
        raise ValueError(f"--scale {scale}: must be finite")

    methods = [make_method(n, scale, blocks, a.cfg_scale) for n in names]
    tune_eps = a.tune_episodes if a.tune_episodes is not None else max(1, episodes // 2)
    total = len(tasks) * len(methods) * len(seeds) * episodes
    if "acg-tuned" in names:
        total += len(tasks) * len(TUNE_SCALES) * len(tune_seeds) * tune_eps
    prog = Progress(total, not a.no_progress)
    print(f"model {a.model} ({model.family}, T = {T}, {model.meta.get('steps')} steps), {len(tasks)} tasks, "
          f"{len(methods)} methods, seeds {seeds[0]}..{seeds[-1]} x {episodes} episodes, execute {execute}, "
          f"ACG scale {scale} blocks {blocks}, device {a.device}", file=sys.stderr)
    tuned = None
    if "acg-tuned" in names:
        cand = [make_method("acg", s, blocks, a.cfg_scale) for s in TUNE_SCALES]
        sweep = evaluate(model, tasks, cand, tune_seeds, tune_eps, execute, a.max_steps, prog)
        best = None
        for m, s in zip(cand, TUNE_SCALES):
            rs = [r for r in sweep if r["scale"] == s]
            key = (np.mean([r["success_rate"] for r in rs]), -np.mean([r["jerk_rms"] for r in rs]))
            if best is None or key > best[0]:
                best = (key, s)
        tuned = best[1]
        print(f"\nacg-tuned: scale {tuned} (success {100 * best[0][0]:.1f} % on tune seeds {tune_seeds}, "
              f"{tune_eps} episodes each)", file=sys.stderr)
        methods = [dataclasses.replace(make_method("acg", tuned, blocks, a.cfg_scale), name="acg-tuned")
                   if m.name == "acg-tuned" else m for m in methods]
    rows = evaluate(model, tasks, methods, seeds, episodes, execute, a.max_steps, prog)
    for r in rows:
        r["model"] = os.path.basename(os.path.normpath(a.model))
        r["family"] = model.family
        r["device"] = a.device
        if r["method"] == "acg-tuned":
            r["tune_seeds"] = tune_seeds
    print(summarize(rows, names, tasks, seeds))
    if a.json:
        tmp = a.json + ".tmp"
        with open(tmp, "w") as f:
            for r in rows:
                f.write(json.dumps(r) + "\n")
        os.replace(tmp, a.json)
    if a.plot:
        plot(rows, names, tasks, seeds, a.plot,
             f"{os.path.basename(os.path.normpath(a.model))}: {len(tasks)} tasks, seeds {seeds[0]}..{seeds[-1]} "
             f"x {episodes} episodes, execute {execute}")
    if a.video:
        vm = [m for m in methods if m.name in ("vanilla", "acg")] or methods[:2]
        video(model, tasks[0], vm, seeds[0], execute, a.max_steps, a.video)
    return 0
