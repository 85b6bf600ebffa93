"""Unit tests of acg.metaworld that need no simulator: the teleoperation noise model (seeded, its
statistics against the rates its parameters define) and the harness's metrics against values
computed by hand."""

import math

import numpy as np
import pytest

from acg.metaworld import metrics, tasks
from acg.metaworld.noise import NoiseModel

ONLY = dict(jitter_std=0.0, jerk_prob=0.0, pause_prob=0.0, overshoot_prob=0.0)


def run(model, actions, episode=0):
    c = model.episode(episode)
    return np.array([c.apply(a) for a in actions]), c


def const(n, v=(0.1, -0.2, 0.05, 1.0)):
    return np.tile(np.array(v, np.float32), (n, 1))


def test_none_is_identity_and_keeps_dtype():
    rng = np.random.default_rng(0)
    a = rng.uniform(-1, 1, size=(500, 4)).astype(np.float32)
    out, c = run(NoiseModel.none(), a)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, a)
    assert c.counts == {"jerk": 0, "pause": 0, "overshoot": 0}


def test_seeded_and_input_untouched():
    a = const(300)
    before = a.copy()
    m = NoiseModel(seed=3)
    x, _ = run(m, a, episode=5)
    y, _ = run(m, a, episode=5)
    z, _ = run(m, a, episode=6)
    w, _ = run(NoiseModel(seed=4), a, episode=5)
    np.testing.assert_array_equal(x, y)
    assert not np.array_equal(x, z) and not np.array_equal(x, w)
    np.testing.assert_array_equal(a, before)


def test_jitter_statistics_and_gripper_untouched():
    n = 40000
    a = const(n, (0.0, 0.0, 0.0, -1.0))
    out, _ = run(NoiseModel(**{**ONLY, "jitter_std": 0.2}), a)
    pos = out[:, :3].astype(np.float64)
    # std of a normal sample estimate: relative error ~ 1/sqrt(2n) = 0.2 %; allow 2 %.
    assert abs(pos.std() - 0.2) < 0.004
    assert abs(pos.mean()) < 0.004
    assert np.all(out[:, 3] == -1.0)
    # independent steps: lag-1 autocorrelation ~ 0
    r = np.corrcoef(pos[:-1, 0], pos[1:, 0])[0, 1]
    assert abs(r) < 0.03


def test_pause_fraction_matches_renewal_rate():
    # Idle steps start a pause with probability p (that step included); a pause lasts L ~ U{4..12}:
    # the long-run paused fraction is E[L] / ((1 - p) / p + E[L]) = 8 / (49 + 8) at p = 0.02.
    p, n = 0.02, 200000
    out, c = run(NoiseModel(**{**ONLY, "pause_prob": p, "pause_min": 4, "pause_max": 12}), const(n))
    paused = np.all(out[:, :3] == 0.0, axis=1)
    want = 8 / ((1 - p) / p + 8)
    assert abs(paused.mean() - want) < 0.01, (paused.mean(), want)
    # pauses counted = runs of paused steps (pauses can abut: count <= runs is not guaranteed, so
    # compare with the rate instead): n / (49 + 8) expected
    assert abs(c.counts["pause"] - n / 57) < 0.05 * n / 57
    lengths = np.diff(np.flatnonzero(np.diff(np.r_[0, paused.astype(int), 0])))[::2]
    assert lengths.min() >= 4


def test_jerk_adds_a_vector_of_the_given_norm():
    n = 20000
    a = const(n, (0.1, 0.1, 0.1, 0.0))
    out, c = run(NoiseModel(**{**ONLY, "jerk_prob": 0.01, "jerk_scale": 0.5, "jerk_steps": 3}), a)
    d = out[:, :3].astype(np.float64) - a[:, :3]
    hit = np.linalg.norm(d, axis=1) > 1e-6
    np.testing.assert_allclose(np.linalg.norm(d[hit], axis=1), 0.5, rtol=1e-5)
    assert hit.sum() == 3 * c.counts["jerk"]
    # start rate: 1 / ((1 - p) / p + 3) per step
    want = n / (99 + 3)
    assert abs(c.counts["jerk"] - want) < 0.1 * want


def test_overshoot_multiplies_the_command():
    a = const(5000, (0.1, -0.2, 0.05, 1.0))
    out, c = run(NoiseModel(**{**ONLY, "overshoot_prob": 0.05, "overshoot_gain": 1.0, "overshoot_steps": 6}), a)
    over = ~np.all(np.isclose(out[:, :3], a[:, :3]), axis=1)
    np.testing.assert_allclose(out[over, :3], 2 * a[over, :3], rtol=1e-6)
    assert over.sum() == 6 * c.counts["overshoot"]


def test_clipped_to_the_action_box():
    out, _ = run(NoiseModel(**{**ONLY, "jitter_std": 5.0}), const(1000, (0.9, -0.9, 0.0, 1.0)))
    assert out.min() >= -1.0 and out.max() <= 1.0


@pytest.mark.parametrize("bad", [dict(jitter_std=-0.1), dict(jerk_prob=1.5), dict(pause_min=0),
                                 dict(pause_min=5, pause_max=4), dict(jerk_scale=float("nan"))])
def test_bad_parameters(bad):
    with pytest.raises(ValueError, match="NoiseModel"):
        NoiseModel(**bad)


def test_metrics_by_hand():
    # Two axes, three steps: |1-0|+|3-1| + |0-2|+|0-0| = 5 over M (N-1) = 4 -> 1.25 per step.
    p = np.array([[0.0, 2.0], [1.0, 0.0], [3.0, 0.0]])
    assert metrics.atv(p, 1.0) == pytest.approx(1.25)
    assert metrics.atv(p, 0.1) == pytest.approx(12.5)
    # p_t = (t^3, 2 t^3): third difference (6, 12) at every step -> sqrt(36 + 144) / dt^3.
    t = np.arange(7, dtype=np.float64)
    q = np.stack([t**3, 2 * t**3], axis=1)
    assert metrics.jerk_rms(q, 1.0) == pytest.approx(math.sqrt(180))
    assert metrics.jerk_rms(q, 0.5) == pytest.approx(math.sqrt(180) * 8)
    # a straight line at constant speed has no jerk
    assert metrics.jerk_rms(np.stack([t, -t, 0 * t], 1), 0.0125) == pytest.approx(0.0, abs=1e-9)
    # one impulse of height h in one axis: third differences h, -3h, 3h, -h over N - 3 = 4 windows
    z = np.zeros((7, 1))
    z[3] = 1.0
    assert metrics.jerk_rms(z, 1.0) == pytest.approx(math.sqrt((1 + 9 + 9 + 1) / 4))
    with pytest.raises(ValueError):
        metrics.jerk_rms(np.zeros((3, 3)), 1.0)
    s = metrics.mean_std([1.0, 2.0, 4.0])
    assert s["mean"] == pytest.approx(7 / 3) and s["std"] == pytest.approx(math.sqrt(((4 / 3) ** 2 + (1 / 3) ** 2 + (5 / 3) ** 2) / 2))
    assert metrics.mean_std([0.5])["std"] == 0.0


def test_metrics_agree_with_the_engine():
    import acg

    rng = np.random.default_rng(1)
    p = rng.normal(size=(40, 3)).astype(np.float32)
    assert metrics.jerk_rms(p, 0.0125) == pytest.approx(acg.jerk_rms(p, dt=0.0125), rel=1e-6)
    assert metrics.atv(p, 0.0125) == pytest.approx(acg.atv(p, dt=0.0125), rel=1e-6)


def test_task_set():
    groups = {tasks.group_of(t) for t in tasks.TASKS}
    assert groups == set(tasks.GROUPS)
    for t in ("button-press-v3", "peg-insert-side-v3", "drawer-open-v3", "assembly-v3", "pick-place-v3"):
        assert t in tasks.TASKS
    assert len(tasks.TASKS) >= 10
    assert tasks.parse_tasks("all") == list(tasks.TASKS)
    assert tasks.parse_tasks("reach-v3, push-v3") == ["reach-v3", "push-v3"]
    for bad, msg in (("reach-v3,nope-v3", "unknown task 'nope-v3'"), ("", "empty"), ("push-v3,push-v3", "twice")):
        with pytest.raises(ValueError, match=msg):
            tasks.parse_tasks(bad)
