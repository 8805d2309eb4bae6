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
