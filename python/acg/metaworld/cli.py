"""`python -m acg.metaworld collect|eval …` (see docs/metaworld.md)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from typing import List, Optional


def _collect(a) -> int:
    from . import collect
    from .noise import NoiseModel
    from .tasks import parse_tasks

    tasks = parse_tasks(a.tasks)
    if a.episodes < 1:
        raise ValueError(f"--episodes {a.episodes}: must be >= 1")
    noise = NoiseModel(seed=a.noise_seed) if not a.no_noise else NoiseModel.none()
    d = collect.collect(tasks, a.episodes, noise, log=lambda s: print(s, file=sys.stderr, flush=True))
    collect.save(d, a.out, noise)
    if a.summary:
        with open(a.summary, "w") as f:
            json.dump({"noise": dataclasses.asdict(noise), "summary": d["summary"]}, f, indent=2)
            f.write("\n")
    print(f"wrote {a.out}: {d['states'].shape[0]} steps of {len(tasks)} tasks", file=sys.stderr)
    return 0


def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m acg.metaworld")
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("collect", help="noisy expert demonstrations")
    c.add_argument("--tasks", default="all")
    c.add_argument("--episodes", type=int, default=40)
    c.add_argument("--noise-seed", type=int, default=0)
    c.add_argument("--no-noise", action="store_true")
    c.add_argument("--out", required=True)
    c.add_argument("--summary", help="write the per-task statistics as JSON")
    e = sub.add_parser("eval", help="closed-loop evaluation of a committed model")
    from .harness import add_eval_args

    add_eval_args(e)
    a = ap.parse_args(argv)
    if getattr(a, "video", None):
        from .envs import use_software_gl

        use_software_gl()
    try:
        if a.cmd == "collect":
            return _collect(a)
        from .harness import run_eval

        return run_eval(a)
    except (ValueError, FileNotFoundError, OSError) as err:
        print(f"acg.metaworld: error: {err}", file=sys.stderr)
        return 1
