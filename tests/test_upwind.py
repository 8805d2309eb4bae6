import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from rovercore.hj import boundary, upwind


@settings(max_examples=30, deadline=None)
@given(st.sampled_from(sorted(upwind.SCHEMES)), st.integers(6, 20), st.floats(-5, 5), st.floats(-5, 5),
       st.sampled_from(["extrapolate", "extrapolate_away_from_zero"]), st.integers(0, 2))
def test_upwind_exact_on_linear_data(scheme, n, slope, offset, bc_name, axis):
    dx = 0.1
    x = np.arange(n) * dx
    shape = [3, 3, 3]
    shape[axis] = n
    lin = (offset + slope * x).reshape([-1 if i == axis else 1 for i in range(3)]) * np.ones(shape)
    vals = jnp.asarray(lin, jnp.float32)
    left, right = upwind.SCHEMES[scheme](vals, dx, axis, boundary.BOUNDARY_CONDITIONS[bc_name])
    if bc_name == "extrapolate":
        sl = slice(None)  # linear extrapolation keeps the data linear: exact everywhere
    else:
        sl = [slice(None)] * 3
        sl[axis] = slice(3, n - 3)  # away-from-zero ghosts bend where the sign flips: interior only
        sl = tuple(sl)
    tol = 2e-3 * (1 + abs(slope)) + 1e-4 * abs(offset) / dx
    np.testing.assert_allclose(np.asarray(left)[sl], slope, atol=tol)
    np.testing.assert_allclose(np.asarray(right)[sl], slope, atol=tol)


def test_periodic_derivative_of_sine_converges():
    errs = []
    for n in (32, 64):
        th = np.arange(n) * 2 * np.pi / n
        v = jnp.asarray(np.sin(th), jnp.float32)
        l, r = upwind.weno5(v, 2 * np.pi / n, 0, boundary.periodic)
        errs.append(max(np.abs(np.asarray(l) - np.cos(th)).max(), np.abs(np.asarray(r) - np.cos(th)).max()))
    assert errs[1] < errs[0] / 8  # at least third order on smooth data
    assert errs[1] < 1e-4


def test_schemes_match_hj_reachability():
    hj = pytest.importorskip("hj_reachability")
    from hj_reachability import boundary_conditions as hbc
    from hj_reachability.finite_differences import upwind_first as uf

    rng = np.random.default_rng(0)
    x = np.linspace(0, 1, 50)
    v = jnp.asarray(np.sin(7 * x) + 3 * np.abs(x - 0.4) + 0.05 * rng.standard_normal(50), jnp.float32)
    for ours, theirs in [("first_order", uf.first_order), ("eno2", uf.ENO2), ("weno3", uf.WENO3),
                         ("weno5", uf.WENO5)]:
        l1, r1 = theirs(v, 0.02, hbc.extrapolate_away_from_zero)
        l2, r2 = upwind.SCHEMES[ours](v, 0.02, 0, boundary.extrapolate_away_from_zero)
        scale = float(jnp.abs(l1).max())
        assert float(jnp.abs(l1 - l2).max()) <= 1e-5 * scale, ours
        assert float(jnp.abs(r1 - r2).max()) <= 1e-5 * scale, ours
