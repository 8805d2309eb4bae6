import json

import numpy as np
import pytest
from typer.testing import CliRunner

from rovercore import __version__
from rovercore.cases import taxinet
from rovercore.cli import app

runner = CliRunner()


def test_help_and_version():
    r = runner.invoke(app, ["--help"])
    assert r.exit_code == 0 and "taxinet" in r.output
    r = runner.invoke(app, ["--version"])
    assert r.exit_code == 0 and __version__ in r.output


def test_taxinet_bound_json_small_grid(tmp_path):
    r = runner.invoke(app, ["taxinet", "--grid", "41,41", "--bounds", "1.0,0.05", "--no-design", "--json",
                            "--out", str(tmp_path / "run")])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)  # the JSON alone on stdout (progress goes to stderr)
    assert out["safe"] == [out["value_x0"][0] > 0]
    assert out["grid"]["shape"] == [41, 41] and out["exact"] is True


def test_taxinet_bad_option_is_a_clear_error():
    r = runner.invoke(app, ["taxinet", "--bounds", "1.0"])
    assert r.exit_code != 0 and "--bounds must be 2" in r.output
    r = runner.invoke(app, ["taxinet", "--bounds", "-1,0.05", "--grid", "21,21", "--no-design"])
    assert r.exit_code == 2 and "must be >= 0" in r.output
    r = runner.invoke(app, ["taxinet", "--errors", "/nonexistent.csv", "--grid", "21,21", "--no-design"])
    assert r.exit_code == 2 and "nonexistent" in r.output


def test_2d_reduction_agrees_with_3d():
    base = dict(bound=(2.0, 0.1), progress=False, design=False)
    v2 = taxinet.run(taxinet.TaxiNetConfig(grid=(51, 41), **base)).value_x0[0]
    # 3-D grid: same p_x, theta resolution; p_y is irrelevant away from its boundary. Leaving
    # the grid counts as failure (every p_y = hi node flows out), so the p_y range reaches
    # well past the 100 m any trajectory from x0 can travel in 20 s and past the scheme's
    # numerical reach on top of that (on [100, 250] the face lowered V(x0) by 0.17)
    cfg3 = taxinet.TaxiNetConfig(grid=(51, 21, 41), lo=(-11.0, 100.0, -0.49), hi=(11.0, 400.0, 0.49), **base)
    v3 = taxinet.run(cfg3).value_x0[0]
    assert v3 == pytest.approx(v2, abs=1e-3)


def test_larger_error_lowers_value():
    vals = [taxinet.run(taxinet.TaxiNetConfig(grid=(41, 41), bound=(e, e / 20), progress=False,
                                              design=False)).value_x0[0] for e in (0.5, 2.0, 6.0)]
    assert vals[0] >= vals[1] >= vals[2]
    assert vals[2] < vals[0]


KEYS = {"x0", "coverages", "bounds", "value_x0", "safe", "max_safe_coverage", "design", "grid", "accuracy",
        "timings"}


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory, shared_dir):
    out = tmp_path_factory.mktemp("taxi") / "run"
    csv = shared_dir / "data" / "taxinet" / "tinytaxinet_xplane_errors.csv"
    cfg = taxinet.quick(taxinet.TaxiNetConfig(errors_csv=str(csv), progress=False, max_safe_scale=True,
                                              coverages=(0.5, 0.7, 0.9, 0.95, 0.99, 1.0)))
    return cfg, taxinet.run(cfg, out=str(out)).to_json(), out


def test_real_data_path_and_keys(quick_run):
    cfg, res, out = quick_run
    assert KEYS <= set(res) and "max_safe_scale" in res
    assert res["error_source"].startswith("real: tinytaxinet_xplane_errors.csv (32 samples)")
    # bound at coverage 1 is the largest |error|: 3.71 m and 7.18 deg (README of the data)
    assert res["bounds"][-1][0] == pytest.approx(3.71, abs=0.01)
    assert res["bounds"][-1][1] == pytest.approx(np.deg2rad(7.18), abs=1e-3)
    d = res["design"]
    assert set(d) >= {"a", "b", "value_x0", "best"} and set(d["best"]) - {"note"} == {"a", "b", "value_x0"}
    # the note says so exactly when no feedback controller of the sweep is safe
    assert ("note" in d["best"]) == (d["best"]["value_x0"] <= 0)
    assert d["outside"].startswith("failure") and res["outside"].startswith("failure")
    assert np.array(d["value_x0"]).shape == (len(d["a"]), len(d["b"]))


def test_value_monotone_in_coverage_and_verdict_flips_once(quick_run):
    cfg, res, out = quick_run
    v, s, covs = res["value_x0"], res["safe"], res["coverages"]
    assert all(a >= b - 1e-6 for a, b in zip(v, v[1:]))
    assert s == [x > 0 for x in v]
    k = sum(s)
    assert s == [True] * k + [False] * (len(s) - k)  # safe up to a coverage, unsafe beyond it
    # the reported coverage lies where the verdict flips, whichever case this run is in
    m = res["max_safe_coverage"]
    expected = (None if k == 0 else (covs[-1], covs[-1]) if k == len(s) else (covs[k - 1], covs[k]))
    if expected is None:
        assert m is None
    else:
        assert expected[0] <= m <= expected[1]
    # the flip itself, along the scale of the bound: safe at the bracket's lower end, not at
    # its upper end, and scale 1 safe exactly when the largest coverage (the same bound) is
    sc = res["max_safe_scale"]
    lo, hi = sc["bracket"]
    assert lo == sc["scale"] < hi <= lo + 1e-2
    assert sc["value_x0"][0] > 0 >= sc["value_x0"][1]
    assert np.allclose(sc["along_bound"], res["bounds"][-1], atol=1e-6)  # 32 samples: coverage > 31/32
    assert (sc["scale"] >= 1.0) == s[-1]


def test_max_safe_coverage_bisects_to_the_flip():
    # V(x0) as a decreasing function of the bound: safe below b = 6, unsafe from there on; the
    # samples' componentwise coverage bound reaches 6 at coverage 0.6 (|e| uniform on 0..10)
    from rovercore import ErrorSamples

    e = np.linspace(0.0, 10.0, 1001)[1:, None] * np.ones((1, 2))
    samples = ErrorSamples(e)
    value = lambda b: 6.0 - b[0]
    lo, hi = taxinet.max_safe_coverage(samples, value, 0.5, 0.7, tol=1e-4)
    assert lo < hi <= lo + 1e-4
    assert value(samples.bound(lo)) > 0 >= value(samples.bound(hi))
    assert lo == pytest.approx(0.6, abs=2e-3)


def test_design_value_equals_a_single_verification(quick_run):
    cfg, res, out = quick_run
    d = res["design"]
    import rovercore as rc

    dyn, ctrl, grid, failure, x0 = taxinet.problem(cfg, grid_shape=cfg.design_grid)
    ver = rc.verify(dyn, ctrl, taxinet.error_box(cfg, 2, d["bound"]), grid, taxinet.failure_fn(cfg), cfg.horizon,
                    progress=False)
    assert d["original"]["value_x0"] == pytest.approx(float(ver.at(x0)), abs=1e-4)
    # and a swept point equals the direct traced evaluation at the same gains
    v_fn = taxinet.value_at_x0_fn(cfg, grid_shape=cfg.design_grid)
    i, j = 2, 3
    direct = float(v_fn(np.asarray(d["bound"], np.float32), np.asarray([d["a"][i], d["b"][j]], np.float32)))
    assert d["value_x0"][i][j] == pytest.approx(direct, abs=1e-5)


def test_worst_case_rollouts_match_verdicts(quick_run):
    cfg, res, out = quick_run
    # beyond the coarse grid's numerical error (a few tenths of a metre here) the verdict is
    # decided, and the worst-case rollout leaves the runway or the grid (which the
    # verification counts as failure) exactly when V(x0) < 0
    decided = {name: tr for name, tr in res["trajectories"].items() if abs(tr["value_x0"]) > 0.5}
    assert decided, "no trajectory with a decided verdict: the check would test nothing"
    lo, hi = np.asarray(cfg.lo)[[0, 2]], np.asarray(cfg.hi)[[0, 2]]
    for name, tr in decided.items():
        unsafe = tr["value_x0"] < 0
        assert (tr["leaves_runway"] or tr["leaves_grid"]) == unsafe, name
        assert (np.abs(np.array(tr["px"])).max() >= cfg.half_width) == tr["leaves_runway"], name
        x = np.stack([tr["px"], tr["theta"]], 1)
        assert bool(((x < lo) | (x > hi)).any()) == tr["leaves_grid"], name


def test_report_figures_and_json_written(quick_run):
    cfg, res, out = quick_run
    for name in res["figures"] + ["report.html", "summary.json"]:
        assert (out / name).stat().st_size > 1000, name
    saved = json.loads((out / "summary.json").read_text())
    assert KEYS <= set(saved)
    html = (out / "report.html").read_text()
    assert "exact" in html and "real: tinytaxinet_xplane_errors.csv" in html
    import rovercore as rc

    ver = rc.load(out / res["saved"]["0.9"])
    assert ver.exact


def test_synthetic_errors_are_labelled_and_calibrated():
    e = taxinet.synthetic_errors(20000, 0)
    centre = e[np.abs(e[:, 0]) < 3]
    assert abs(np.mean(e[:, 0]) - 0.09) < 0.1
    assert np.quantile(np.abs(e[:, 0]), 0.999) > 3.71  # heavier tails than the 32 real samples
    s, label = taxinet.load_errors(taxinet.TaxiNetConfig())
    assert "SYNTHETIC" in label
    assert centre.shape[0] > 0


# ---------------------------------------------------------------- the state-dependent study
SD_KEYS = {"global", "state-dependent", "alpha", "delta", "global_box", "region_boxes", "region_guarantee",
           "global_guarantee", "partition", "error_source", "controller_period_s"}


@pytest.fixture(scope="module")
def sd_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("taxi_sd") / "run"
    cfg = taxinet.TaxiNetConfig(grid=(41, 41), coverages=(0.9,), design=False, synthetic_samples=5000,
                                progress=False, scheduler="inprocess", state_dependent=True, controller_period=0.05)
    res = taxinet.run(cfg, out=str(out))
    return cfg, res, res.to_json(), out


def test_state_dependent_bounds_and_guarantees(sd_run):
    cfg, res, js, out = sd_run
    sd = js["state_dependent"]
    assert SD_KEYS <= set(sd) and "SYNTHETIC state-dependent" in sd["error_source"]
    g = sd["region_guarantee"]
    regions = g["regions"]
    assert [r["source"] for r in regions] == ["region"] * 3
    assert sum(r["n_samples"] for r in regions) == cfg.synthetic_samples
    assert g["alpha"] == sd["global_guarantee"]["alpha"] == cfg.calibration_alpha
    assert g["delta"] == sd["global_guarantee"]["delta"] == cfg.calibration_delta
    # the synthetic errors are several times larger off the centre line: the centre's box is
    # below the pooled box, the outer ones above it (each component)
    boxes, glob = np.asarray(sd["region_boxes"]), np.asarray(sd["global_box"])
    assert np.all(boxes[1] < glob) and np.all(boxes[[0, 2]] > glob)
    # the guarantee is worded as a statement about the data's distribution, and travels into the
    # verification's description
    assert "distribution the samples came from" in g["statement"]
    ver = res.sd_verifications["state-dependent"]
    assert ver.description["error"]["guarantee"] == g


def test_state_dependent_values_budget_and_sampling(sd_run):
    cfg, res, js, out = sd_run
    sd = js["state_dependent"]
    for name in ("global", "state-dependent"):
        r = sd[name]
        assert r["safe"] == (r["value_x0"] > 0) and 0.0 <= r["safe_fraction"] <= 1.0
        # the per-node traced solve (the budget's) against verify(): the same box at every node for
        # the global one; verify's state-dependent set rounds node boxes up, so it is no higher
        if name == "global":
            assert r["value_x0_traced"] == pytest.approx(r["value_x0"], abs=1e-3)
        else:
            assert r["value_x0"] <= r["value_x0_traced"] + 1e-3
        b = r["budget"]
        lo, hi = b["bracket"]
        assert lo == b["scale"] < hi <= lo + 2e-3 * max(hi, 1.0)
        assert b["value_x0"][0] > 0 >= b["value_x0"][1]
        assert (b["scale"] >= 1.0) == (r["value_x0_traced"] > 0)
        # sampling only adds error: the sampled loop's V(x0) is no higher, and never labelled exact
        s = r["sampled"]
        assert s["controller_period_s"] == 0.05 and s["value_x0"] <= r["value_x0"] + 1e-3
        assert not s["exact"] and "sampled-data" in s["answer"]
        assert res.sd_verifications[f"{name}, sampled"].problem["controller_period"] == 0.05
    # the per-region bound is the smaller one where x0's trajectories live: a larger budget
    assert sd["state-dependent"]["budget"]["scale"] > sd["global"]["budget"]["scale"]


def test_state_dependent_outputs(sd_run):
    cfg, res, js, out = sd_run
    for name in ("state_bound.png", "safe_sets.png"):
        assert name in js["figures"] and (out / name).stat().st_size > 1000
    saved = json.loads((out / "summary.json").read_text())
    assert saved["state_dependent"]["state-dependent"]["budget"] == js["state_dependent"]["state-dependent"]["budget"]
    assert "State-dependent bound" in (out / "report.html").read_text()
    lines = "\n".join(res.report_lines())
    assert "state-dependent: V(x0)" in lines and "sampled at 0.05 s" in lines
    import rovercore as rc

    again = rc.load(out / js["saved"]["state_dependent: state-dependent"])
    assert float(again.at(np.zeros(2))) == pytest.approx(js["state_dependent"]["state-dependent"]["value_x0"],
                                                          abs=1e-5)


def test_state_dependent_design_point_equals_the_traced_solve():
    from rovercore.cases.taxinet import state

    cfg = taxinet.TaxiNetConfig(design_n=(2, 2), design_grid=(31, 31), synthetic_samples=5000, progress=False,
                                scheduler="inprocess", state_dependent=True)
    samples, _ = taxinet.load_errors(cfg)
    region, _ = state.calibrated_bounds(cfg, samples)
    payload = state.region_payload(region)
    sup = np.asarray(payload["boxes"]).reshape(-1, 2).max(0)
    d = taxinet.design_sweep(cfg, sup, region=payload)
    # a swept point (the high-gain corner, safe here: V(x0) away from the saturated +-10) equals
    # verify() at those gains under the same bound, up to verify's rounding of the node boxes up
    # to a few levels (never above)
    a, b = d["a"][0], d["b"][0]
    assert 0 < d["value_x0"][0][0] < 9
    dyn, ctrl, grid, _, x0 = taxinet.problem(cfg, gains=(a, b), grid_shape=cfg.design_grid)
    import rovercore as rc

    ver = rc.verify(dyn, ctrl, region, grid, taxinet.failure_fn(cfg), cfg.horizon, progress=False)
    assert float(ver.at(x0)) <= d["value_x0"][0][0] + 1e-4
    assert float(ver.at(x0)) == pytest.approx(d["value_x0"][0][0], abs=0.05)


def test_real_errors_with_states_via_cli(tmp_path, shared_dir):
    csv = shared_dir / "data" / "taxinet" / "tinytaxinet_xplane_errors.csv"
    r = runner.invoke(app, ["taxinet", "--errors", str(csv), "--state-columns", "cte_true_m,he_true_deg",
                            "--region-edges", "-8,0,8", "--alpha", "0.1", "--delta", "none", "--grid", "31,31",
                            "--coverages", "0.9", "--no-design", "--json", "--scheduler", "inprocess",
                            "--out", str(tmp_path / "run")])
    assert r.exit_code == 0, r.output
    sd = json.loads(r.stdout)["state_dependent"]
    regions = sd["region_guarantee"]["regions"]
    # every true crosstrack of the CSV is within 4 m: no data beyond +-8 m, 20 rows below 0, 12 above
    assert [x["n_samples"] for x in regions] == [0, 20, 12, 0]
    assert [x["source"] for x in regions] == ["global fallback", "region", "region", "global fallback"]
    assert regions[0]["box"] == regions[3]["box"] == sd["global_box"]
    assert sd["region_guarantee"]["method"] == "split conformal per region" and sd["delta"] is None
    assert "real: tinytaxinet_xplane_errors.csv" in sd["error_source"]


def test_state_dependent_bad_options_are_clear_errors(shared_dir):
    csv = str(shared_dir / "data" / "taxinet" / "tinytaxinet_xplane_errors.csv")
    r = runner.invoke(app, ["taxinet", "--state-columns", "cte_true_m,he_true_deg", "--no-design"])
    assert r.exit_code != 0 and "--errors" in r.output
    r = runner.invoke(app, ["taxinet", "--controller-period", "0.05", "--no-design"])
    assert r.exit_code != 0 and "add --state-dependent" in r.output
    r = runner.invoke(app, ["taxinet", "--errors", csv, "--state-dependent", "--grid", "21,21", "--coverages", "0.9",
                            "--no-design", "--scheduler", "inprocess"])
    assert r.exit_code == 2 and "--state-columns" in r.output
    r = runner.invoke(app, ["taxinet", "--errors", csv, "--state-columns", "cte_true_m,he_true_deg", "--fallback",
                            "error", "--grid", "21,21", "--coverages", "0.9", "--no-design", "--scheduler",
                            "inprocess", "--alpha", "0.1", "--delta", "none"])
    assert r.exit_code == 2 and "has 0 samples" in r.output
    r = runner.invoke(app, ["taxinet", "--state-dependent", "--bounds", "1.0,0.05", "--no-design"])
    assert r.exit_code == 2 and "cannot be combined with --bounds" in r.output


def test_synthetic_state_errors_follow_the_readme_numbers():
    from rovercore.cases.taxinet import state

    e, x = state.synthetic_state_errors(40000, 1)
    assert x.shape == e.shape == (40000, 2)
    assert np.all((x >= [-11.0, -0.49]) & (x <= [11.0, 0.49]))
    centre, off = np.abs(x[:, 0]) < 8.0, np.abs(x[:, 0]) >= 8.0
    # std about 1.7 m / 3 deg near the centre line, about 3.5 m / 9 deg at |cte| >= 8 m
    np.testing.assert_allclose(e[centre].std(0), [1.68, np.deg2rad(3.16)], rtol=0.03)
    np.testing.assert_allclose(e[off].std(0), [3.5, np.deg2rad(9.0)], rtol=0.08)
    # the error does not depend on the heading: the same spread for theta < 0 and theta > 0
    neg, pos = centre & (x[:, 1] < 0), centre & (x[:, 1] > 0)
    np.testing.assert_allclose(e[neg].std(0), e[pos].std(0), rtol=0.05)
    s, label = taxinet.load_errors(taxinet.TaxiNetConfig(state_dependent=True, synthetic_samples=1000))
    assert "SYNTHETIC state-dependent" in label and s.states.shape == (1000, 2)


def test_region_bound_on_the_3d_grid_leaves_p_y_exact():
    from rovercore.cases.taxinet import state
    import rovercore as rc

    reg = rc.RegionError((0,), [(-8.0, 8.0)], [[7.0, 0.3], [3.0, 0.1], [6.0, 0.2]], guarantee='{"a": 1}')
    reg3 = state.on_grid(reg, 3)
    assert reg3.components == (0,) and reg3.guarantee == reg.guarantee
    np.testing.assert_allclose(np.asarray(reg3.at(np.array([9.0, 120.0, 0.1]), 0.0)), [6.0, 0.0, 0.2])
    grid = rc.Grid((-11.0, 100.0, -0.49), (11.0, 250.0, 0.49), (23, 5, 9))
    nb = state.node_boxes(reg3, grid)
    assert nb.shape == (23, 5, 9, 3) and np.all(nb[:, :, :, 1] == 0.0)
    # one spacing (1 m) either side, closed: the neighbourhoods of the nodes at p_x = -7 and 7
    # reach the edges -8 and 8 and take the outer regions' boxes
    px = grid.axes[0]
    np.testing.assert_allclose(nb[:, 0, 0, 0], np.where(px <= -7.0, 7.0, np.where(px >= 7.0, 6.0, 3.0)))
