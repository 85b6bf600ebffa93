"""Smoothness metrics of an end-effector trajectory, as the ACG paper reports them, with the
engine's definitions (src/metrics.rs, `acg.atv` / `acg.jerk_rms`) applied to the executed path:

  ATV      = 1/(M (N-1)) sum_t sum_j |p_{t+1,j} - p_{t,j}| / dt
  JerkRMS  = sqrt(1/(N-3) sum_t ||D^3 p_t / dt^3||^2),   D^3 the third forward difference

p_t the hand position (m) after control step t, N the steps of the episode, M = 3 axes, dt the
control period (Meta-World: 0.0125 s), so ATV is in m/s and JerkRMS in m/s^3.
"""

from __future__ import annotations

import math
from typing import Dict, Sequence

import numpy as np


def atv(path: np.ndarray, dt: float) -> float:
    p = np.asarray(path, dtype=np.float64)
    if p.ndim != 2 or p.shape[0] < 2:
        raise ValueError(f"ATV needs a path [N >= 2, M], got shape {p.shape}")
    return float(np.abs(np.diff(p, axis=0)).sum() / (p.shape[1] * (p.shape[0] - 1)) / dt)


def jerk_rms(path: np.ndarray, dt: float) -> float:
    p = np.asarray(path, dtype=np.float64)
    if p.ndim != 2 or p.shape[0] < 4:
        raise ValueError(f"JerkRMS needs a path [N >= 4, M], got shape {p.shape}")
    d3 = (p[3:] - 3 * p[2:-1] + 3 * p[1:-2] - p[:-3]) / dt**3
    return float(math.sqrt((d3 * d3).sum(axis=1).mean()))


def mean_std(xs: Sequence[float]) -> Dict[str, float]:
    """Mean and sample standard deviation (ddof = 1; 0 for a single value)."""
    a = np.asarray(list(xs), dtype=np.float64)
    if a.size == 0:
        return {"mean": float("nan"), "std": float("nan"), "n": 0}
    return {"mean": float(a.mean()), "std": float(a.std(ddof=1)) if a.size > 1 else 0.0, "n": int(a.size)}
