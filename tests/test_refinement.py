"""Three-valued verdicts by refinement (rovercore.refinement) against a closed form.

The loop: x' = u with the law u = 1 whatever the estimate (so the error plays no part and
the closed form is plain transport), failure l(x) = min(B - x, 0.5 - 0.6 exp(-((x - C) / W)^2)):
the half-line x >= B and a well of half-width W sqrt(ln 1.2) around C, far thinner than the
coarse cell, whose nodes see l = 0.5 there. V(x) = min_{s in [0, T]} l(x + s), so the exact
BRT is [C - d - T, C + d] u [B - T, inf). The coarse grid misses the well: V there is flat and
positive, the one-grid margin rule (cell diagonal x |grad V|) calls those states safe. C lies
on a node of both finer grids, which see the well.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

import rovercore as rc
from rovercore import refinement as R

B, C, W, T = 2.5, -1.0 + 34.0 / 15.0, 0.01, 1.0
D = W * math.sqrt(math.log(1.2))  # the well's half-width where l < 0


def l_fn(x):
    return jnp.minimum(B - x[0], 0.5 - 0.6 * jnp.exp(-((x[0] - C) / W) ** 2))


def exact_unsafe(x):
    x = np.asarray(x, float)
    return ((x >= C - D - T) & (x <= C + D)) | (x >= B - T)


@pytest.fixture(scope="module")
def coarse():
    dyn = rc.ControlAffineDynamics(lambda x, t: 0.0 * x, lambda x, t: jnp.eye(1), [0.0], [2.0])
    ctrl = rc.AnalyticController(lambda xh: 1.0 + 0.0 * xh[0], monotone=True)
    g = rc.Grid([-1.0], [3.0], [41])
    return rc.verify(dyn, ctrl, rc.BoxError([0.05]), g, l_fn, T, saved_slices=6, progress=False)


@pytest.fixture(scope="module")
def refined(coarse):
    return {band: R.refine(coarse, (1.5, 2.25), band=band, progress=False) for band in (False, True)}


def test_the_coarse_grid_is_wrong_near_the_boundary(coarse, refined):
    x = coarse.grid.axes[0]
    v = np.asarray(coarse.value.values[-1])
    margin = refined[False].margins[0]
    wrong = exact_unsafe(x) & (v > margin)  # truly unsafe, safe by the one-grid margin rule
    assert wrong.sum() >= 5
    # the wrong nodes include one inside the band around the coarse zero level set (x = 1.2)
    assert wrong[np.argmin(np.abs(x - 1.2))]


def test_global_refinement_calls_no_truly_unsafe_node_safe(coarse, refined):
    r = refined[False]
    x = coarse.grid.axes[0]
    assert not np.any((r.classes == R.SAFE) & exact_unsafe(x))
    # the finer grids see the well: the nodes the coarse grid got wrong are unresolved
    assert np.all(r.classes[exact_unsafe(x) & (x < 1.4)] == R.UNRESOLVED)
    # and the refinement stays useful: states far from both failure features stay safe
    assert np.all(r.classes[x < C - D - T - 0.15] == R.SAFE)
    assert np.all(r.classes[x >= B - T + 0.15] == R.UNSAFE)
    n = r.counts()
    assert sum(n.values()) == coarse.grid.size
    assert r.volumes()["safe"] == pytest.approx(n["safe"] * coarse.grid.cell_volume)


def test_the_band_catches_the_coarse_error_near_the_boundary(coarse, refined):
    r = refined[True]
    x = coarse.grid.axes[0]
    i = np.argmin(np.abs(x - 1.2))
    assert r.classes[i] == R.UNRESOLVED  # not safe: the band's finer grids disagree with the coarse one
    answered = np.all(np.isfinite(r.values[1:]), axis=0)
    assert answered[i]
    assert not np.any((r.classes == R.SAFE) & exact_unsafe(x) & answered)
    # outside the band only the coarse grid speaks (the band's premise), so the far part of
    # the well's shadow keeps the coarse verdict: only a global refinement sees it
    assert np.any((r.classes == R.SAFE) & exact_unsafe(x) & ~answered)


def test_band_against_a_global_fine_solve(coarse, refined):
    band, glob = refined[True], refined[False]
    v_c = np.asarray(coarse.value.values[-1])
    near = R._band_mask(v_c, coarse.grid, 3, band.margins[0])
    diff = band.values[1:, near] - glob.values[1:, near]
    assert np.all(np.isfinite(diff))
    # the held layer's boundary data lies below the coarse solution: the band errs towards
    # unsafe (never above the global solve beyond float32 noise) ...
    assert diff.max() <= 1e-3
    # ... by at most what the coarse V moves over one of the held intervals (its saved times)
    slices = np.asarray(coarse.value.values)
    assert np.abs(diff).max() <= np.abs(np.diff(slices, axis=0)).max()
    # on the band's nodes it never calls a state safe that the global refinement does not
    assert not np.any((band.classes[near] == R.SAFE) & (glob.classes[near] != R.SAFE))


def test_three_grids_give_an_observed_order(refined):
    for r in refined.values():
        conv = r.convergence
        assert conv["order"] is not None and conv["order"] > 0
        e01, e12 = conv["differences"]
        h = conv["cell_diagonals"]
        p = conv["order"]
        assert (h[0] ** p - h[1] ** p) / (h[1] ** p - h[2] ** p) == pytest.approx(e01 / e12, rel=1e-6)


def test_observed_order_recovers_a_known_order():
    h = np.array([0.1, 0.1 / 1.5, 0.1 / 2.25])
    for p in (1.0, 2.0, 3.5):
        v = 0.7 * h ** p  # V_k = V* + c h_k^p
        assert R.observed_order(h, (v[0] - v[1], v[1] - v[2])) == pytest.approx(p, rel=1e-6)
    assert R.observed_order(h, (0.01, 0.02)) is None  # the differences grow: no convergence


def test_falsified_states_are_unsafe_and_counted_by_their_grid_class(coarse):
    x = np.array([[1.2], [2.8], [-0.9]])
    r = R.refine(coarse, (1.5,), falsified=x[:2], progress=False)
    s = r.soundness()
    assert s["falsified"] == 2 and s["falsified_in_safe"] == 0
    assert r.convergence["order"] is None  # two grids only
    cls = r.classify(x)
    assert cls[0] == R.UNRESOLVED and cls[1] == R.UNSAFE and cls[2] == R.SAFE
    assert r.is_safe(x).tolist() == [False, False, True]
    # a "falsified" state the grids call safe is counted there (and warned about)
    with pytest.warns(RuntimeWarning, match="falsified"):
        bad = R.refine(coarse, (1.5,), falsified=x[2:], progress=False)
    assert bad.soundness()["falsified_in_safe"] == 1


def test_saved_atomically_and_json(coarse, tmp_path, refined):
    import json

    r = refined[True]
    path = r.save(str(tmp_path / "refinement"))
    data = np.load(path, allow_pickle=False)
    assert np.array_equal(data["classes"], r.classes)
    rec = json.loads((tmp_path / "refinement.json").read_text())
    assert rec["counts"] == r.counts() and rec["band"]["boxes"]
    assert not list(tmp_path.glob("*.tmp-*"))
    assert any("safe" in line for line in r.report_lines())
    assert r.describe()["counts"] == r.counts() and r.describe()["band"]


def test_refined_grid_divides_the_spacing():
    g = rc.Grid([0.0, -np.pi], [1.0, np.pi], [11, 16], periodic_dims=1)
    f = R.refined_grid(g, 1.5)
    assert f.shape == (16, 24)
    assert all(a / b >= 1.5 - 1e-9 for a, b in zip(g.spacing, f.spacing))


def test_bad_input_is_a_clear_error(coarse, tmp_path):
    with pytest.raises(ValueError, match="> 1"):
        R.refine(coarse, (1.0,), progress=False)
    with pytest.raises(ValueError, match="increasing"):
        R.refine(coarse, (2.0, 1.5), progress=False)
    with pytest.raises(ValueError, match="margin"):
        R.refine(coarse, (1.5,), margin=-1.0, progress=False)
    with pytest.raises(ValueError, match="forward time"):
        R.refine(coarse, (1.5,), t=2 * T, progress=False)
    with pytest.raises(ValueError, match="falsified"):
        R.refine(coarse, (1.5,), falsified=np.zeros((2, 3)), progress=False)
    loaded = rc.load(coarse.save(str(tmp_path / "v.nc")))
    with pytest.raises(ValueError, match="problem record"):
        R.refine(loaded, (1.5,), progress=False)


def test_taxinet_cli_refine_counts(tmp_path):
    """`rovercore taxinet --refine 1.5` on a small grid with one bound: three grids, every node
    in one class, x0's class, the files and the summary entry."""
    import json

    from typer.testing import CliRunner

    from rovercore.cli import app

    out = tmp_path / "run"
    # first order: the wiring and the counts, with the smallest programs to compile
    res = CliRunner().invoke(app, ["taxinet", "--bounds", "2.0,0.08", "--grid", "31,31", "--no-design",
                                   "--accuracy", "low", "--refine", "1.5", "--json", "--out", str(out)])
    assert res.exit_code == 0, res.output
    s = json.loads(res.output[res.output.index("{"):])
    ref = s["refinement"]
    assert ref["factors"] == [1.5, 2.25] and not ref["band"]
    run = ref["runs"]["bound"]
    assert [g["shape"] for g in run["grids"]] == [[31, 31], [46, 46], [69, 69]]
    assert sum(run["counts"].values()) == 31 * 31
    assert run["counts"]["safe"] > 0 and run["counts"]["unsafe"] > 0
    # x0's class agrees with its values and margins on the three grids
    r = np.load(out / "refinement_bound.npz", allow_pickle=False)
    assert r["classes"].shape == (31, 31)
    v0 = run["x0_values"]
    assert v0[0] == pytest.approx(s["value_x0"][0], abs=1e-4)
    assert run["x0_class"] in ("safe", "unresolved", "unsafe")
    if run["x0_class"] == "safe":
        assert min(v0) > 0
    for f in ("refinement.png", "refinement.html", "refinement_bound.json", "summary.json"):
        assert (out / f).is_file(), f
    assert json.loads((out / "summary.json").read_text())["refinement"]["runs"]["bound"]["counts"] == run["counts"]
    assert "Three-valued verdicts by refinement" in (out / "report.html").read_text()
    bad = CliRunner().invoke(app, ["taxinet", "--bounds", "2.0,0.08", "--grid", "31,31", "--no-design",
                                   "--refine", "0.5", "--out", str(tmp_path / "bad")])
    assert bad.exit_code != 0 and "ratio > 1" in bad.output


def test_band_boxes_follow_the_components_and_wrap_periodic_axes():
    g = rc.Grid([0.0, -np.pi], [1.0, np.pi], [21, 16], periodic_dims=1)
    v = np.ones(g.shape)
    v[3:5, 2:4] = -1.0  # two separate blobs: sign changes at nodes 2..5 and 14..17 of the bounded axis
    v[15:17, 2:4] = -1.0
    mask = R._band_mask(v, g, 1, np.zeros(g.shape))
    assert mask[2:6, 1:5].all() and not mask[9:12].any()
    boxes = R._band_boxes(mask, g, 1)
    assert len(boxes) == 2
    for lo, hi in boxes:
        assert (lo[1], hi[1]) == (0, 15)  # the periodic axis whole
    assert sorted(b[0][0] for b in boxes) == [0, 12] and sorted(b[1][0] for b in boxes) == [7, 19]
    # padded until they touch: one merged box
    assert len(R._band_boxes(mask, g, 4)) == 1


def test_a_band_as_large_as_the_domain_is_the_global_solve(coarse, refined):
    r = R.refine(coarse, (1.5, 2.25), band=True, band_pad=40, progress=False)
    assert "whole domain" in r.band["treatment"]
    assert np.array_equal(r.values, refined[False].values) and np.array_equal(r.classes, refined[False].classes)


def test_refine_flag_factors():
    from rovercore.cases.refinement_report import parse_factors

    assert parse_factors("1.5") == (1.5, 2.25) and parse_factors("1.5,2") == (1.5, 2.0)
    assert parse_factors(None) == () and parse_factors("") == ()
    for bad in ("1", "2,1.5", "x"):
        with pytest.raises(ValueError, match="--refine"):
            parse_factors(bad)


def test_soundness_report_counts_falsified_states_inside_safe(coarse, refined):
    from rovercore.falsify import Falsification, soundness_report

    x = np.array([[1.2], [2.8], [-0.9]])
    f = Falsification(states=x, min_l=np.array([-0.1, -0.1, 0.2]), errors=np.empty((0,)), method="given",
                      confirmed=np.array([True, True, False]))
    rep = soundness_report(coarse, f, refinement=refined[False])
    # x = 1.2 lies outside the coarse BRT beyond the margin (the coarse grid misses the well) ...
    assert rep["falsified_outside_brt"] == 1
    # ... and the refinement calls it unresolved, not safe
    assert rep["falsified_in_safe"] == 0 and rep["falsified_in_unresolved"] == 1
    assert "falsified_in_safe" not in soundness_report(coarse, f)
