"""Closed-form solutions of REFERENCE.md section 1, each at two resolutions."""

import jax.numpy as jnp
import numpy as np
import pytest

import rovercore as rc


# ---------------------------------------------------------------- 1.1 scalar loop
def scalar_loop_exact(x, T, k=1.0, eb=1.5, c=1.0):
    return np.where(np.abs(x) < eb, c - eb + (eb - np.abs(x)) * np.exp(-k * T), c - np.abs(x))


def scalar_loop_errors(n, accuracy="very_high"):
    k, eb, c = 1.0, 1.5, 1.0
    dyn = rc.ControlAffineDynamics(lambda x, t: -k * x, lambda x, t: jnp.zeros((1, 0)), [], [],
                                   Gd=lambda x, t: jnp.array([[-k]]), d_lo=[-eb], d_hi=[eb])
    g = rc.Grid([-3], [3], [n])
    x = g.axes[0]
    vf = rc.solve(dyn, g, c - np.abs(x), [0, -0.25, -0.5, -1.0], accuracy=accuracy, progress=False)
    return [float(np.abs(np.asarray(vf.values[i + 1]) - scalar_loop_exact(x, T)).max())
            for i, T in enumerate([0.25, 0.5, 1.0])]


def test_scalar_loop_with_perception_error():
    coarse, fine = scalar_loop_errors(151), scalar_loop_errors(601)  # dx = 0.04, 0.01
    # The reference's first-order solver at dx = 0.01 reached 0.011 / 0.013 / 0.032.
    assert fine[0] < 0.004 and fine[1] < 0.006 and fine[2] < 0.01, fine
    assert all(f < 0.7 * c for f, c in zip(fine, coarse)), (coarse, fine)


def test_scalar_loop_first_order():
    fine = scalar_loop_errors(601, "low")
    assert fine[0] < 0.011 and fine[1] < 0.013 and fine[2] < 0.032, fine


def growing_error_exact(x, T, c):
    """x' = -(x + e), |e| <= c t (t forward from 0), l = 1 - |x|: the worst error pushes
    outward, x(t) = |x0| e^-t + c (t - 1 + e^-t), which falls and then rises, so the
    tube's value is 1 - max(|x0|, x(T))."""
    a = np.abs(x)
    return 1.0 - np.maximum(a, a * np.exp(-T) + c * (T - 1.0 + np.exp(-T)))


def growing_error_errors(n, T=1.0, c=2.0):
    dyn = rc.ControlAffineDynamics(lambda x, t: 0.0 * x, lambda x, t: jnp.eye(1), [-5.0], [5.0])
    ctrl = rc.AnalyticController(lambda xh: -xh, monotone=True)
    g = rc.Grid([-3], [3], [n])
    x = g.axes[0]
    ver = rc.verify(dyn, ctrl, rc.GrowingBoxError([c]), g, lambda s: 1.0 - jnp.abs(s[0]), T, progress=False)
    v = np.asarray(ver.value.values[-1])
    band = np.abs(x) <= 2.0
    edge = float(x[(v <= 0) & (x > 0)].min())
    return float(np.abs(v - growing_error_exact(x, T, c))[band].max()), edge


def test_scalar_loop_under_growing_error_is_the_tube_not_a_waiting_tube():
    """A time-varying Hamiltonian: the BRT is the variational inequality's. The min(H, 0)
    form (V may not increase) would let the state wait for the larger error of later
    times and reach from x > 0.62 here, not x > e - 2 = 0.718 (V off by 0.04)."""
    coarse, edge_c = growing_error_errors(151)
    fine, edge = growing_error_errors(601)
    assert fine < 0.005 and fine < coarse, (coarse, fine)
    assert np.e - 2 <= edge <= np.e - 2 + 0.01 + 1e-6, edge


# ---------------------------------------------------------------- 1.2 Dubins wall
def dubins_wall_exact(y, th, T, v=1.0, w=1.0):
    r = v / w
    phi0 = np.arcsin(np.maximum(0.0, -np.sin(th)))
    return y - r * (np.cos(np.maximum(phi0 - w * T, 0.0)) - np.cos(phi0))


def dubins_wall_errors(ny, nth):
    dyn = rc.ControlAffineDynamics(lambda x, t: jnp.stack([jnp.sin(x[1]), 0.0 * x[0]]),
                                   lambda x, t: jnp.array([[0.0], [1.0]]), [-1.0], [1.0], control="max")
    g = rc.Grid([-1.0, -np.pi], [3.0, np.pi], [ny, nth], periodic_dims=1)
    Y, TH = np.meshgrid(*g.axes, indexing="ij")
    times = [0.0, -0.5, -1.0, -2.0]
    vf = rc.solve(dyn, g, Y, times, accuracy="very_high", progress=False)
    band = (Y >= 0.0) & (Y <= 1.5)  # away from the far (upper) boundary
    return [float(np.abs(np.asarray(vf.values[i + 1]) - dubins_wall_exact(Y, TH, T))[band].max())
            for i, T in enumerate([0.5, 1.0, 2.0])]


def test_dubins_wall():
    coarse, fine = dubins_wall_errors(81, 64), dubins_wall_errors(161, 128)
    # The reference's second-order solver on 161 x 128 reached 0.002 / 0.004 / 0.006.
    assert fine[0] < 0.004 and fine[1] < 0.006 and fine[2] < 0.01, fine
    assert all(f < c for f, c in zip(fine, coarse)), (coarse, fine)


# ------------------------------------------------- 1.3 double integrator reach set
def min_time(x, y):
    xs = -y * np.abs(y) / 2
    t_above = y + np.sqrt(np.maximum(4 * x + 2 * y ** 2, 0))
    t_below = -y + np.sqrt(np.maximum(-4 * x + 2 * y ** 2, 0))
    return np.where(x > xs, t_above, np.where(x < xs, t_below, np.abs(y)))


def double_integrator_gap(n, t=1.0, r=0.1):
    """How far beyond r + dx the numerical reach set strays from {T <= t}, and the misses."""
    dyn = rc.ControlAffineDynamics(lambda s, tt: jnp.stack([s[1], 0.0 * s[0]]),
                                   lambda s, tt: jnp.array([[0.0], [1.0]]), [-1.0], [1.0], control="min")
    g = rc.Grid([-2, -2], [2, 2], [n, n])
    X, Y = np.meshgrid(*g.axes, indexing="ij")
    l = np.hypot(X, Y) - r
    vf = rc.solve(dyn, g, l, [0.0, -t], accuracy="very_high", progress=False)
    inside = np.asarray(vf.values[-1]) <= 0
    # distance of each grid node to the true reach set, from a fine sample of {T <= t}
    fx, fy = np.meshgrid(np.linspace(-2, 2, 801), np.linspace(-2, 2, 801), indexing="ij")
    truth = min_time(fx, fy) <= t
    pts = np.stack([fx[truth], fy[truth]], -1)
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(pts).query(np.stack([X[inside], Y[inside]], -1))
    dx = g.spacing[0]
    missed = (min_time(X, Y) <= t) & ~inside
    return float(dist.max() - (r + dx)), int(missed.sum())


@pytest.mark.parametrize("n", [81, 161])
def test_double_integrator_reach_set(n):
    gap, missed = double_integrator_gap(n)
    # The numerical reach set lies within r + dx of {T <= t} (REFERENCE 1.3) ...
    assert gap <= 1e-9, gap
    # ... and contains every node that can reach the origin itself within t.
    assert missed == 0
