#!/usr/bin/env python3
"""The per-call overhead of the Python path (acg.Policy.sample) over the Rust path
(acg::Policy::sample), side by side in one run, on the tiny fixture model.

Both paths get the same inputs (tests/fixtures/tiny: obs_b1, noise_b1) and the same settings;
each call is timed alone after a warm-up. The Rust figures come from examples/bench_overhead.rs,
run as a subprocess in alternation with the Python loop (R P R P R P), so machine drift hits both.
The Python path is also split per call into the engine's own time (Policy._debug_last_call's
enter/exit, taken inside Rust with the GIL released) and the rest: argument conversion,
observation building, GIL release and re-acquisition, the output array.

    cargo build --release --example bench_overhead
    python tools/bench_python_overhead.py [--calls 2000] [--rounds 3]
"""

import argparse
import json
import pathlib
import platform
import subprocess
import time

import numpy as np
from safetensors.numpy import load_file

import acg

ROOT = pathlib.Path(__file__).resolve().parents[1]
TINY = ROOT / "tests" / "fixtures" / "tiny"
# (name, sample arguments, share of --calls): as examples/bench_overhead.rs.
SETTINGS = [
    ("vanilla, 1 step", dict(guidance="vanilla", steps=1), 1),
    ("acg, 16 steps", dict(guidance="acg", steps=16), 5),
]


def cpu_name():
    for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor()


def python_round(policy, obs, noise, calls):
    out = {}
    for name, kw, share in SETTINGS:
        n = max(calls // share, 10)
        wall, engine = [], []
        for i in range(n + n // 10):
            t0 = time.perf_counter_ns()
            a = policy.sample(*obs, noise=noise, **kw)
            t1 = time.perf_counter_ns()
            rec = policy._debug_last_call
            if i >= n // 10:
                wall.append((t1 - t0) / 1e3)
                engine.append((rec["exit_ns"] - rec["enter_ns"]) / 1e3)
        del a
        wall, engine = np.array(wall), np.array(engine)
        out[name] = dict(p10=np.percentile(wall, 10), p50=np.median(wall), p90=np.percentile(wall, 90),
                         around=np.median(wall - engine))
    return out


def rust_round(exe, calls):
    r = subprocess.run([str(exe), str(TINY / "f32"), str(TINY / "obs_b1.safetensors"),
                        str(TINY / "noise_b1.safetensors"), str(calls)], capture_output=True, text=True, check=True)
    rows = [json.loads(l) for l in r.stdout.splitlines() if l.strip()]
    return {row["setting"]: dict(p10=row["p10_us"], p50=row["p50_us"], p90=row["p90_us"]) for row in rows}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--calls", type=int, default=2000)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    exe = ROOT / "target" / "release" / "examples" / "bench_overhead"
    if not exe.exists():
        raise SystemExit(f"{exe} missing: cargo build --release --example bench_overhead")
    d = load_file(str(TINY / "obs_b1.safetensors"))
    obs = (d["vl_embeds"], d["state"], d["embodiment_id"])
    noise = load_file(str(TINY / "noise_b1.safetensors"))["noise"]
    policy = acg.Policy(TINY / "f32")
    rust, py = [], []
    for _ in range(args.rounds):
        rust.append(rust_round(exe, args.calls))
        py.append(python_round(policy, obs, noise, args.calls))
    print(f"machine: {cpu_name()}, {len(__import__('os').sched_getaffinity(0))} cores; "
          f"Python {platform.python_version()}, numpy {np.__version__}, acg {acg.__version__}")
    print(f"tiny model (tests/fixtures/tiny/f32), batch 1, 7 VL tokens; {args.calls} timed calls per round "
          f"(a fifth for ACG), {args.rounds} rounds (R P alternating); medians over rounds, µs")
    print("| setting | Rust p10 | Python p10 | Rust p50 | Python p50 | Python − Rust (p10 / p50) "
          "| Python, outside the engine (same calls) |")
    print("|---|---|---|---|---|---|---|")
    for name, _, _ in SETTINGS:
        m = lambda side, q: np.median([x[name][q] for x in side])  # noqa: E731
        r10, p10, r50, p50 = m(rust, "p10"), m(py, "p10"), m(rust, "p50"), m(py, "p50")
        print(f"| {name} | {r10:.1f} | {p10:.1f} | {r50:.1f} | {p50:.1f} | {p10 - r10:+.1f} / {p50 - r50:+.1f} "
              f"| {m(py, 'around'):.1f} |")
    print("per round, Rust p50 / Python p50:", "; ".join(
        f"{name}: " + ", ".join(f"{r[name]['p50']:.1f}/{q[name]['p50']:.1f}" for r, q in zip(rust, py))
        for name, _, _ in SETTINGS))


if __name__ == "__main__":
    main()
