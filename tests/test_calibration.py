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


# ---------------------------------------------------------------- per region of the true state
# errors whose spread depends on the true state: sigma 1 for |x_0| < 6, 3 beyond (a partition
# on component 0 with edges -6 and 6: regions 0 and 2 are wide, region 1 narrow)
EDGES = (-6.0, 6.0)


def _region_of(x0):
    return np.searchsorted(np.asarray(EDGES), x0, side="right")


def _state_errors(rng, N):
    x = np.stack([rng.uniform(-10.0, 10.0, N), rng.uniform(-1.0, 1.0, N)], 1)
    sd = np.where(np.abs(x[:, :1]) >= 6.0, 3.0, 1.0) * np.array([1.0, 0.5])
    return x, rng.normal(size=(N, 2)) * sd


def _in_region(rng, r, M):
    """M test pairs (states, errors) drawn from the distribution conditional on region r."""
    lo, hi = [(-10.0, -6.0), (-6.0, 6.0), (6.0, 10.0)][r]
    x = np.stack([rng.uniform(lo, hi, M), rng.uniform(-1.0, 1.0, M)], 1)
    sd = (3.0 if r != 1 else 1.0) * np.array([1.0, 0.5])
    return x, rng.normal(size=(M, 2)) * sd


def test_split_conformal_per_region_covers_each_region():
    """Mondrian conformal: given the true state lies in region r, a new error is inside r's box
    with probability >= 1 - alpha; the rate is the mean of k_r / (n_r + 1) over calibration sets.
    The global box at the same alpha does not give that in the wide regions."""
    rng = np.random.default_rng(3)
    N, alpha, reps = 150, 0.1, 2000
    hits, theory, global_hits = np.zeros(3), np.zeros(3), np.zeros(3)
    for _ in range(reps):
        x, e = _state_errors(rng, N)
        s = rc.ErrorSamples(e, states=x)
        reg = s.calibrated(alpha, joint=True, reference=[1.0, 0.5], regions=((0,), [EDGES]))
        glob = np.asarray(s.calibrated(alpha, joint=True, reference=[1.0, 0.5]).bound, float)
        g = json.loads(reg.guarantee)
        assert all(entry["source"] == "region" for entry in g["regions"])
        boxes = np.asarray(reg.boxes, float)
        for r in range(3):
            xt, et = _in_region(rng, r, 1)
            assert _region_of(xt[0, 0]) == r
            hits[r] += np.all(np.abs(et[0]) <= boxes[r])
            global_hits[r] += np.all(np.abs(et[0]) <= glob)
            n_r = g["regions"][r]["n_samples"]
            theory[r] += g["regions"][r]["rank"] / (n_r + 1)
    rate, theory = hits / reps, theory / reps
    se = np.sqrt(theory * (1 - theory) / reps)
    assert np.all(rate >= 1 - alpha - 3 * se)
    assert np.all(np.abs(rate - theory) <= 4 * se)
    # the pooled box undercovers the wide regions (and is needlessly wide in the narrow one)
    assert global_hits[0] / reps < 1 - alpha - 5 * se[0] and global_hits[2] / reps < 1 - alpha - 5 * se[2]


def test_pac_per_region_holds_with_probability_one_minus_delta():
    """Each region's box covers >= 1 - alpha of its conditional error distribution with
    probability >= 1 - delta over calibration sets (exact coverage from the normal CDF)."""
    rng = np.random.default_rng(4)
    N, alpha, delta, reps = 400, 0.1, 0.1, 1000
    bad = np.zeros((3, 2))
    for _ in range(reps):
        x, e = _state_errors(rng, N)
        reg = rc.ErrorSamples(e, states=x).calibrated(alpha, delta, regions={"components": [0], "edges": [EDGES]})
        boxes = np.asarray(reg.boxes, float)
        sd = np.array([[3.0], [1.0], [3.0]]) * np.array([1.0, 0.5])
        per = 2 * stats.norm.cdf(boxes / sd) - 1  # exact per-component coverage in each region
        bad += per < 1 - alpha
    rate, se = bad / reps, math.sqrt(delta * (1 - delta) / reps)
    assert np.all(rate <= delta + 3 * se)
    assert np.all(rate >= 0.02)  # the rank is the smallest with the guarantee: misses do happen


def test_regions_with_too_few_samples_fall_back_or_refuse():
    rng = np.random.default_rng(5)
    x, e = _state_errors(rng, 300)
    few = x[:, 0] < -6.0  # keep 4 of region 0's samples: too few for alpha = 0.1 (needs 9)
    x, e = np.concatenate([x[~few], x[few][:4]]), np.concatenate([e[~few], e[few][:4]])
    s = rc.ErrorSamples(e, states=x, state_names=("p", "q"))
    reg = s.calibrated(0.1, regions=((0,), [EDGES]))
    g = json.loads(reg.guarantee)
    assert [r["source"] for r in g["regions"]] == ["global fallback", "region", "region"]
    assert g["regions"][0]["n_samples"] == 4 and g["regions"][0]["rank"] is None
    glob = s.calibrated(0.1)
    np.testing.assert_array_equal(np.asarray(reg.boxes)[0], np.asarray(glob.bound))
    assert g["global"] == json.loads(glob.guarantee)
    assert g["regions"][0]["state_bounds"] == {"p": ["-inf", -6.0]}
    assert "not conditional on this region" in g["regions"][0]["statement"]
    assert "distribution the samples came from" in g["statement"]
    # PAC: the union bound counts only the regions with their own box (the fallback one carries
    # the global box's event, counted once)
    delta = 0.05
    gp = json.loads(s.calibrated(0.1, delta, regions=((0,), [EDGES])).guarantee)
    own = sum(r["source"] == "region" for r in gp["regions"])
    assert 0 < own < len(gp["regions"])
    assert f"all {own} regions calibrated on their own samples at once with probability >= {1 - own * delta:g}" \
        in gp["statement"]
    assert f"fallback region(s) as well, >= {1 - (own + 1) * delta:g}" in gp["statement"]
    assert f"all {len(gp['regions'])} regions" not in gp["statement"]
    # every region's own box is its rank's sample per component (componentwise box), rounded
    # up to float32: at least rank k of the region's n samples inside
    idx = _region_of(x[:, 0])
    for r in (1, 2):
        b = np.asarray(reg.boxes, float)[r]
        kth = np.sort(np.abs(e[idx == r]), axis=0)[g["regions"][r]["rank"] - 1]
        assert np.all(kth <= b) and np.all(b - kth <= 1e-6 * kth)
    with pytest.raises(ValueError, match=r"region \[0\] \(-inf <= p < -6.0\) has 4 samples"):
        s.calibrated(0.1, regions=((0,), [EDGES]), fallback="error")
    with pytest.raises(ValueError, match="fallback"):
        s.calibrated(0.1, regions=((0,), [EDGES]), fallback="guess")
    with pytest.raises(ValueError, match="needs the true states"):
        rc.ErrorSamples(e).calibrated(0.1, regions=((0,), [EDGES]))
    with pytest.raises(ValueError, match="index the 2 state"):
        s.calibrated(0.1, regions=((2,), [EDGES]))
    with pytest.raises(ValueError, match="increasing"):
        s.calibrated(0.1, regions=((0,), [(6.0, -6.0)]))
    with pytest.raises(ValueError, match="states must be"):
        rc.ErrorSamples(e, states=x[:, :1])
    with pytest.raises(ValueError, match="non-finite"):
        rc.ErrorSamples(e, states=np.where(x > 9.9, np.nan, x))


def test_region_guarantee_travels_into_the_verification():
    rng = np.random.default_rng(6)
    x = rng.uniform(-1.0, 2.0, (400, 1))
    e = rng.normal(size=(400, 1)) * np.where(x > 0.5, 0.1, 0.02)
    reg = rc.ErrorSamples(e, states=x).calibrated(0.05, 0.05, regions=((0,), [(0.5,)]))
    assert np.asarray(reg.boxes)[1, 0] > np.asarray(reg.boxes)[0, 0]
    dyn = rc.ControlAffineDynamics(lambda x, t: np.zeros(1, np.float32) - 0.5 + 0.0 * x,
                                   lambda x, t: np.eye(1, dtype=np.float32), [-1.0], [1.0])
    # not declared monotone: the control set is computed before the solve (interval inclusion)
    law = rc.AnalyticController(lambda xh: -xh[0], monotone=False)
    ver = rc.verify(dyn, law, reg, rc.Grid([-1.0], [2.0], [61]), lambda x: x[0], 0.3, progress=False)
    assert ver.description["error"]["guarantee"] == json.loads(reg.guarantee)


def test_from_csv_reads_the_true_states(shared_dir):
    path = shared_dir / "data" / "taxinet" / "tinytaxinet_xplane_errors.csv"
    deg = math.pi / 180
    s = rc.ErrorSamples.from_csv(path, ["cte_err_m", "he_err_deg"], scale=[1.0, deg],
                                 state_columns=["cte_true_m", "he_true_deg"], state_scale=[1.0, deg])
    assert s.states.shape == (32, 2) and s.state_names == ("cte_true_m", "he_true_deg")
    assert s.states[0, 0] == pytest.approx(-2.166944) and s.states[0, 1] == pytest.approx(-14.485318 * deg)
    # the error is the estimate minus the truth (README of the data)
    with open(path) as fh:
        first = fh.readlines()[1].split(",")
    assert s.errors[0, 0] == pytest.approx(float(first[4]) - float(first[2]), abs=1e-5)
    with pytest.raises(ValueError, match="no column"):
        rc.ErrorSamples.from_csv(path, ["cte_err_m", "he_err_deg"], state_columns=["cte_true_m", "nope"])
    with pytest.raises(ValueError, match="one true-state column per error column"):
        rc.ErrorSamples.from_csv(path, ["cte_err_m", "he_err_deg"], state_columns=["cte_true_m"])
