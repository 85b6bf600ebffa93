"""sample releases the GIL: two policies in two Python threads are inside the engine at the same
time. Measured, not inferred from a speed-up: each call records (in Rust, with the GIL released)
when the engine's sampling began and ended on one monotonic clock, and the test looks for a call
of one thread that overlaps a call of the other."""

import threading
import time

import acg
import numpy as np

from conftest import FIXTURES


def run_in_threads(policies, obs, calls, steps):
    windows = [[] for _ in policies]
    errors = []
    start = threading.Barrier(len(policies))

    def worker(i, p):
        try:
            start.wait()
            for k in range(calls):
                p.sample(*obs, seed=k, steps=steps)
                rec = p._debug_last_call
                windows[i].append((rec["enter_ns"], rec["exit_ns"]))
        except Exception as e:  # reported by the main thread
            errors.append(e)

    threads = [threading.Thread(target=worker, args=(i, p)) for i, p in enumerate(policies)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    return windows


def overlapping_pairs(a, b):
    return sum(1 for a0, a1 in a for b0, b1 in b if a0 < b1 and b0 < a1)


def test_two_policies_in_two_threads_sample_at_the_same_time(obs_b1):
    p1, p2 = acg.Policy(FIXTURES / "f32"), acg.Policy(FIXTURES / "f32")
    w1, w2 = run_in_threads([p1, p2], obs_b1, calls=20, steps=32)
    assert len(w1) == len(w2) == 20
    assert all(e > s for s, e in w1 + w2)
    n = overlapping_pairs(w1, w2)
    print(f"{n} overlapping (thread 1 call, thread 2 call) pairs of 20 x 20")
    assert n > 0, "the two threads were never inside sample at the same time: is the GIL held?"


def test_one_policy_shared_by_two_threads_runs_one_call_at_a_time(obs_b1):
    p = acg.Policy(FIXTURES / "f32")
    # Both threads use the same policy; its lock serialises the calls, which must not interfere.
    results = [[], []]
    barrier = threading.Barrier(2)

    def worker(i):
        barrier.wait()
        for k in range(10):
            results[i].append(p.sample(*obs_b1, seed=100 * i + k, steps=8))

    ts = [threading.Thread(target=worker, args=(i,)) for i in range(2)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    # The same requests run alone give the same actions: concurrent calls did not interfere.
    for i in range(2):
        for k in range(10):
            np.testing.assert_array_equal(results[i][k], p.sample(*obs_b1, seed=100 * i + k, steps=8))


def test_the_main_thread_runs_python_while_a_chunk_is_sampled(obs_b1):
    p = acg.Policy(FIXTURES / "f32")
    done = threading.Event()
    ticks = 0

    def long_sample():
        p.sample(*obs_b1, seed=1, steps=300)
        done.set()

    t = threading.Thread(target=long_sample)
    t.start()
    while not done.is_set():
        ticks += 1
        time.sleep(0.001)
    t.join()
    rec = p._debug_last_call
    print(f"{ticks} main-thread ticks during a {(rec['exit_ns'] - rec['enter_ns']) / 1e6:.0f} ms chunk")
    assert ticks >= 10
