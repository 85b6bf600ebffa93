"""C-contiguous float32 inputs are read where they lie: the engine records the addresses of the
float data it sampled from (Policy._debug_last_call), and they are the caller's arrays' own
(ndarray.ctypes.data). Other layouts and dtypes are converted, and then the addresses differ."""

import acg
import numpy as np
import pytest

from conftest import FIXTURES


@pytest.fixture(scope="module")
def policy():
    return acg.Policy(FIXTURES / "f32")


def test_c_contiguous_float32_inputs_are_not_copied(policy, obs_b1):
    vl, state, ids = obs_b1
    assert vl.dtype == np.float32 and vl.flags.c_contiguous
    before = vl.copy()
    policy.sample(vl, state, ids, seed=0)
    rec = policy._debug_last_call
    assert rec["vl_embeds"] == vl.ctypes.data
    assert rec["state"] == state.ctypes.data
    assert rec["vl_embeds_uncond"] is None
    np.testing.assert_array_equal(vl, before)  # read, not written


def test_read_only_arrays_and_uncond_tokens_are_read_in_place(policy, obs_b1):
    vl, state, ids = obs_b1
    vl = vl.copy()
    vl.flags.writeable = False
    uncond = np.zeros((1, 3, 64), np.float32)
    policy.sample(vl, state, ids, guidance="cfg", scale=1.5, vl_embeds_uncond=uncond, seed=0)
    rec = policy._debug_last_call
    assert rec["vl_embeds"] == vl.ctypes.data
    assert rec["vl_embeds_uncond"] == uncond.ctypes.data


def test_a_contiguous_view_is_read_in_place(policy):
    # A C-contiguous slice of a bigger array (item 1 of a batch of 3) is not copied either.
    big = np.random.default_rng(0).standard_normal((3, 7, 64)).astype(np.float32)
    view = big[1:2]
    assert view.flags.c_contiguous and not view.flags.owndata
    policy.sample(view, np.zeros((1, 10), np.float32), np.array([0]), seed=0)
    assert policy._debug_last_call["vl_embeds"] == big.ctypes.data + 7 * 64 * 4


@pytest.mark.parametrize(
    "convert",
    [
        lambda a: a.astype(np.float64),
        lambda a: np.asfortranarray(a.repeat(2, axis=0))[:1],
        lambda a: np.repeat(a, 2, axis=2)[..., ::2],
    ],
    ids=["float64", "fortran", "strided"],
)
def test_other_layouts_are_converted_once(policy, obs_b1, convert):
    vl, state, ids = obs_b1
    x = convert(vl)
    assert not (x.dtype == np.float32 and x.flags.c_contiguous)
    got = policy.sample(x, state, ids, seed=0)
    assert policy._debug_last_call["vl_embeds"] != x.ctypes.data
    np.testing.assert_array_equal(got, policy.sample(vl, state, ids, seed=0))


def test_the_result_is_a_fresh_float32_array(policy, obs_b1):
    a = policy.sample(*obs_b1, seed=0)
    b = policy.sample(*obs_b1, seed=0)
    assert a.dtype == np.float32 and a.shape == (1, 16, 8) and a.flags.c_contiguous
    assert a.ctypes.data != b.ctypes.data
    a[:] = 0  # writable, and owned by the caller
    assert np.abs(b).sum() > 0
