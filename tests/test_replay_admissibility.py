"""The replay's admissibility of a held error under a state-dependent bound ebar(x, t).

The error e_k is held over a piece while the state moves, so it must lie in ebar along the
whole path, not only at the substep ends: a thin region where ebar is small can sit between
two substep ends. The reference loop x' = clip(-x_hat) (x_hat = x + e), failure |x| >= 1,
with a zero-error band of width 5e-4 at |x| = 0.5: at x in the band e = 0 and u = -x points
back towards 0, so no admissible signal takes x0 = 0 across it (truly safe), while with no
band in the way e = -1.9 held drives x0 = 0 to 1 at t = ln(1.9 / 0.9) < 1 s (truly unsafe).
"""

import jax.numpy as jnp
import numpy as np

import rovercore as rc
from rovercore import falsify
from rovercore.replay import replay
from rovercore.state_error import RegionError, StateDependentError

W, T, DT = 5e-4, 1.0, 0.05
K = int(round(T / DT))


def loop():
    dyn = rc.ControlAffineDynamics(lambda x, t: 0.0 * x, lambda x, t: jnp.eye(1), [-10.0], [10.0])
    ctrl = rc.AnalyticController(lambda xh: -xh, monotone=True)
    return dyn, ctrl


def fail(x):
    return 1.0 - jnp.abs(x[0])


def band(at=0.5):
    """ebar = 2 except 0 on [at, at + W] and [-at - W, -at]."""
    return RegionError([0], [[-at - W, -at, at, at + W]], np.array([[2.0], [0.0], [2.0], [0.0], [2.0]]))


def test_thin_band_between_substep_ends_is_not_confirmed():
    dyn, ctrl = loop()
    err = band()
    held = np.full((1, K, 1), -1.9)  # pushes x0 = 0 across the band within one substep
    r = replay(dyn, ctrl, err, fail, np.zeros((1, 1)), held, dt=DT, horizon=T)
    assert r.min_l[0] < -0.1  # the float64 path does reach the failure set ...
    assert not r.admissible[0] and not r.confirmed[0]  # ... but only through the band, where e must be 0
    a = falsify.adversarial(dyn, ctrl, err, fail, np.zeros((1, 1)), T, dt=DT, iterations=20, starts=2,
                            progress=False)
    assert not a.confirmed[0]


def test_unsafe_state_of_the_same_loop_is_still_confirmed():
    dyn, ctrl = loop()
    err = band(at=3.0)  # the band lies beyond the failure set: nothing in the way
    held = np.full((1, K, 1), -1.9)
    r = replay(dyn, ctrl, err, fail, np.zeros((1, 1)), held, dt=DT, horizon=T)
    assert r.admissible[0] and r.confirmed[0]
    a = falsify.adversarial(dyn, ctrl, err, fail, np.zeros((1, 1)), T, dt=DT, iterations=20, starts=2,
                            progress=False)
    assert a.confirmed[0]


def _ebar(x):
    return 0.2 + 0.6 * np.sin(15.0 * x) ** 2


def _dense_admissible(x0, es, fine=400):
    """Independent reference: Euler with ``fine`` steps per piece, |e_k| <= ebar at every point
    (ebar in numpy)."""
    x, h = float(x0), DT / fine
    for e in es:
        xs = np.empty(fine + 1)
        xs[0] = x
        for j in range(fine):
            x = x + h * np.clip(-(x + e), -10.0, 10.0)
            xs[j + 1] = x
        if np.any(abs(e) > _ebar(xs)):
            return False
    return True


def test_admissible_witnesses_hold_along_a_dense_path():
    """Whatever the replay calls admissible keeps |e_k| <= ebar on a 400-point-per-piece path;
    the check is not vacuous (small errors pass) and it rejects some of the large ones."""
    dyn, ctrl = loop()
    err = StateDependentError(lambda x, t: 0.2 + 0.6 * jnp.sin(15.0 * x) ** 2, [-4.0], [4.0])
    rng = np.random.default_rng(3)
    B = 24
    x0 = rng.uniform(-0.8, 0.8, (B, 1))
    scale = np.where(np.arange(B) < 8, 0.19, 0.3)[:, None, None]  # the first 8 stay under min ebar = 0.2
    es = rng.uniform(-1.0, 1.0, (B, K, 1)) * scale
    r = replay(dyn, ctrl, err, fail, x0, es, dt=DT, horizon=T)
    assert np.all(r.admissible[:8])
    assert not np.all(r.admissible)
    assert r.admissible[8:].any()  # some large signals pass too: the dense check below has teeth
    for i in np.flatnonzero(r.admissible):
        assert _dense_admissible(x0[i, 0], es[i, :, 0]), i
