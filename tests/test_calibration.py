"""Calibrated error boxes (ErrorSamples.calibrated): the finite-sample guarantees checked by
simulation against known distributions, with fixed seeds (deterministic, not flaky)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy import stats

import rovercore as rc

REPS = 4000


def _coverage_of(box, test):
    """Fraction of the test errors (M, n) inside the box."""
    return np.mean(np.all(np.abs(test) <= np.asarray(box.bound, float), axis=1))


def _draw(rng, shape, kind):
    if kind == "normal":
        return rng.normal(size=shape) * np.array([1.0, 3.0])[: shape[-1]]
    return rng.laplace(size=shape) * np.array([0.5, 2.0])[: shape[-1]]


@pytest.mark.parametrize("kind", ["normal", "laplace"])
def test_split_conformal_marginal_coverage(kind):
    """Marginal coverage >= 1 - alpha: one fresh test error per repetition, averaged over many
    calibration sets; the exact marginal coverage is k / (N + 1), so it is also <= that + 1/(N+1)."""
    rng = np.random.default_rng(0)
    N, alpha = 40, 0.1
    hits = 0
    for _ in range(REPS):
        box = rc.ErrorSamples(_draw(rng, (N, 2), kind)).calibrated(alpha, joint=True, reference=[1.0, 3.0])
        hits += _coverage_of(box, _draw(rng, (1, 2), kind)) == 1.0
    k = math.ceil((N + 1) * (1 - alpha))
    rate, se = hits / REPS, math.sqrt(k / (N + 1) * (1 - k / (N + 1)) / REPS)
    assert rate >= 1 - alpha - 3 * se  # the guarantee (up to Monte Carlo error)
    assert abs(rate - k / (N + 1)) <= 4 * se  # and it is what the theory says, not far above


@pytest.mark.parametrize("joint", [False, True])
def test_pac_coverage_holds_with_probability_one_minus_delta(joint):
    """With probability >= 1 - delta over calibration sets, the coverage (measured on a large
    test set, or exactly from the normal CDF per component) is >= 1 - alpha."""
    rng = np.random.default_rng(1)
    N, alpha, delta, reps = 200, 0.1, 0.1, 1500
    scale = np.array([1.0, 3.0])
    bad = np.zeros(1 if joint else 2)
    for _ in range(reps):
        box = rc.ErrorSamples(rng.normal(size=(N, 2)) * scale).calibrated(alpha, delta, joint=joint,
                                                                           reference=scale if joint else None)
        b = np.asarray(box.bound, float) / scale  # standard-normal half-widths
        per = 2 * stats.norm.cdf(b) - 1  # exact coverage of each component's interval
        # joint: the whole box's coverage; componentwise: each component's own guarantee
        bad += (np.prod(per) if joint else per) < 1 - alpha
    # the miss rate is at most delta (binomial error over the repetitions), and near it: the
    # rank is the smallest that gives the guarantee, so the box is not needlessly wide
    rate, se = bad / reps, math.sqrt(delta * (1 - delta) / reps)
    assert np.all(rate <= delta + 3 * se)
    # the smallest rank whose miss probability P(Binomial(N, 1 - alpha) >= k) is <= delta,
    # found here by a plain search: the measured miss rate is that probability
    k = next(k for k in range(1, N + 1) if stats.binom.sf(k - 1, N, 1 - alpha) <= delta)
    assert np.all(np.abs(rate - stats.binom.sf(k - 1, N, 1 - alpha)) <= 4 * se)


def test_the_guarantee_travels_into_the_verification():
    rng = np.random.default_rng(2)
    samples = rc.ErrorSamples(rng.normal(size=(500, 1)) * 0.1)
    box = samples.calibrated(0.05, 0.01)
    g = json.loads(box.guarantee)
    assert g["method"].startswith("PAC") and g["alpha"] == 0.05 and g["delta"] == 0.01 and g["n_samples"] == 500
    assert "distribution the samples came from" in g["statement"]
    # the box holds the threshold sample: at least rank k of the N samples lie inside
    assert np.sum(np.abs(samples.errors[:, 0]) <= float(box.bound[0])) >= g["rank"]
    dyn = rc.ControlAffineDynamics(lambda x, t: np.zeros(1, np.float32) - 0.5 + 0.0 * x,
                                   lambda x, t: np.eye(1, dtype=np.float32), [-1.0], [1.0])
    law = rc.AnalyticController(lambda xh: -xh[0], monotone=True)
    ver = rc.verify(dyn, law, box, rc.Grid([-1.0], [2.0], [61]), lambda x: x[0], 0.3, progress=False)
    assert ver.description["error"]["guarantee"] == g
    assert "guarantee" not in box.scaled(2.0).describe()  # a scaled box has another coverage


def test_too_few_samples_or_bad_levels_are_refused():
    few = rc.ErrorSamples(np.ones((5, 1)))
    with pytest.raises(ValueError, match="too few"):
        few.calibrated(0.1)  # ceil(6 * 0.9) = 6 > 5
    with pytest.raises(ValueError, match="too few"):
        few.calibrated(0.1, 0.05)
    with pytest.raises(ValueError, match="alpha"):
        few.calibrated(0.0)
    with pytest.raises(ValueError, match="delta"):
        few.calibrated(0.5, 1.0)
    with pytest.raises(ValueError, match="reference"):
        rc.ErrorSamples(np.ones((50, 2))).calibrated(0.5, joint=True, reference=[1.0, 0.0])
