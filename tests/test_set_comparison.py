"""HJ vs set-based comparison: the immrax peer is a real over-approximation, the rasteriser
is exact, and the quick case study keeps the expected ordering of the methods."""

import itertools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("immrax")

from rovercore.cases.set_comparison import setbased  # noqa: E402
from rovercore.controllers import MLPController  # noqa: E402
from rovercore.grid import Grid  # noqa: E402
from rovercore.systems import dubins_car  # noqa: E402


def relu_net(seed, hidden=(24, 24), **kw):
    rng = np.random.default_rng(seed)
    sizes = [3, *hidden, 1]
    ws = [(rng.normal(0, 1.2 / np.sqrt(a), (b, a)), rng.normal(0, 0.3, b)) for a, b in zip(sizes[:-1], sizes[1:])]
    return MLPController(ws, tuple(["relu"] * len(hidden) + ["identity"]), 3, u_lo=[-1.0], u_hi=[1.0], **kw)


def test_relu_layers_fold_normalisation_and_scaling_exactly():
    net = relu_net(0, in_mean=[10.0, 0.5, 0.1], in_std=[5.0, 2.0, 1.5], out_scale=[0.7], out_offset=[0.2])
    layers = setbased.relu_layers(net)
    x = np.random.default_rng(1).uniform([0, -5, -3], [20, 5, 3], (500, 3)).astype(np.float32)
    z = x.T.astype(np.float64)
    for k, (W, b) in enumerate(layers):
        z = W.astype(np.float64) @ z + b.astype(np.float64)[:, None]
        if k < len(layers) - 1:
            z = np.maximum(z, 0)
    np.testing.assert_allclose(np.clip(z.T, -1, 1), np.asarray(net(jnp.asarray(x))), atol=2e-5)
    with pytest.raises(ValueError, match="periodic"):
        setbased.relu_layers(MLPController([(np.ones((4, 4)), np.zeros(4)), (np.ones((1, 4)), np.zeros(1))],
                                           ("relu", "identity"), 3, (2,)))


def test_rasterise_equals_brute_force_with_periodic_wrap():
    grid = Grid([0.0, -1.0, -np.pi], [4.0, 1.0, np.pi], (9, 7, 12), periodic_dims=2)
    rng = np.random.default_rng(0)
    c = rng.uniform(np.asarray(grid.lo), np.asarray(grid.hi), (40, 3))
    w = rng.uniform(0, [1.5, 0.8, 2.5], (40, 3))
    w[:3, 2] = 7.0  # longer than the period: covers the axis
    lo, hi = c - w / 2, c + w / 2
    got = setbased.rasterise(grid, lo, hi)
    want = np.zeros(grid.shape, bool)
    h = np.asarray(grid.spacing)
    period = float(grid.hi[2] - grid.lo[2])
    for idx in itertools.product(*(range(n) for n in grid.shape)):
        node = np.array([grid.axes[d][idx[d]] for d in range(3)])
        clo, chi = node - h / 2, node + h / 2
        for b in range(len(lo)):
            ok = all(clo[d] <= hi[b, d] + 1e-9 and chi[d] >= lo[b, d] - 1e-9 for d in range(2))
            if ok:  # theta: the cell meets the box modulo the period
                ok = any(clo[2] + k * period <= hi[b, 2] + 1e-9 and chi[2] + k * period >= lo[b, 2] - 1e-9
                         for k in (-2, -1, 0, 1, 2))
            if ok:
                want[idx] = True
                break
    assert np.array_equal(got, want)
    with pytest.raises(ValueError, match="lo > hi"):
        setbased.rasterise(grid, hi, lo)


def test_immrax_boxes_contain_sampled_backward_closed_loop_trajectories():
    """Every sampled time-reversed trajectory under an admissible error signal stays in the
    boxes: the set-based result over-approximates (checked with finer steps than immrax's)."""
    dyn = dubins_car(1.0, 1.0)
    net = relu_net(3)
    ebar = np.array([0.3, 0.3, 0.1], np.float32)
    lo0, hi0 = setbased.obstacle_partition((16.0, 0.0), 1.0, 2, 4)
    dt, T = 0.02, 1.0
    blo, bhi = setbased.reach_boxes(dyn, net, ebar, lo0, hi0, T, dt, batch=8)
    K = int(round(T / dt))
    assert blo.shape == (len(lo0), K + 1, 3)
    rng = np.random.default_rng(0)
    S, sub = 400, 10  # samples per box, RK4 substeps per immrax step
    box = rng.integers(0, len(lo0), S)
    x0 = rng.uniform(lo0[box], hi0[box]).astype(np.float32)
    # errors: a corner or a uniform point per step, held over the step
    corner = rng.integers(0, 2, (K, S, 3)) * 2 - 1
    unif = rng.uniform(-1, 1, (K, S, 3))
    e = np.where(rng.random((K, S, 1)) < 0.5, corner, unif).astype(np.float32) * ebar

    def rev(y, ek):
        u = net(y + ek)
        th = y[..., 2]
        return -jnp.stack([jnp.cos(th), jnp.sin(th), u[..., 0]], -1)

    @jax.jit
    def sim(y, es):
        def step(y, ek):
            h = dt / sub
            for _ in range(sub):
                k1 = rev(y, ek)
                k2 = rev(y + h / 2 * k1, ek)
                k3 = rev(y + h / 2 * k2, ek)
                k4 = rev(y + h * k3, ek)
                y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            return y, y

        return jnp.concatenate([y[None], jax.lax.scan(step, y, es)[1]], 0)

    ys = np.asarray(sim(jnp.asarray(x0), jnp.asarray(e)))  # (K + 1, S, 3)
    tol = 1e-4 + 0.5 * dt ** 2  # Euler's local error against the exact flow, per step
    for k in range(K + 1):
        lo_k, hi_k = blo[box, k], bhi[box, k]
        assert np.all(ys[k] >= lo_k - tol) and np.all(ys[k] <= hi_k + tol), f"escaped at step {k}"
    # and the boxes are not trivially the whole space
    assert np.all(bhi[:, -1, :2] - blo[:, -1, :2] < 10.0)


def test_cells_plus_box_control_set_is_the_intersection_and_sound():
    import rovercore as rc
    from rovercore.perception import BoxError

    net = relu_net(5, hidden=(16, 16))
    grid = Grid([0.0, -2.0, -np.pi], [4.0, 2.0, np.pi], (11, 11, 10), periodic_dims=2)
    dyn = dubins_car(1.0, 1.0)
    err = BoxError([0.5, 0.5, 0.1])
    sets = {m: rc.control_set(net.with_bounds(method=m), err, grid, dynamics=dyn, progress=False)
            for m in ("cells", "box", "cells+box")}
    both = sets["cells+box"]
    np.testing.assert_allclose(both.lo, np.maximum(sets["cells"].lo, sets["box"].lo))
    np.testing.assert_allclose(both.hi, np.minimum(sets["cells"].hi, sets["box"].hi))
    rng = np.random.default_rng(0)
    x = np.asarray(grid.states(np.float32)).reshape(-1, 3)
    lo, hi = np.asarray(both.lo[0]).reshape(-1), np.asarray(both.hi[0]).reshape(-1)
    for _ in range(20):
        u = np.clip(np.asarray(net(jnp.asarray(x + rng.uniform(-1, 1, x.shape) * [0.5, 0.5, 0.1],
                                               jnp.float32)))[:, 0], -1, 1)
        assert np.all(u >= lo - 1e-5) and np.all(u <= hi + 1e-5)


def _nested_masks(grid, horizons, radii):
    """method -> T -> the nodes within radii[method] + T of the obstacle's centre (16, 0)."""
    x, y = np.meshgrid(grid.axes[0], grid.axes[1], indexing="ij")
    d = np.hypot(x - 16.0, y)[..., None] * np.ones(grid.shape)
    return {m: {T: d <= r + T for T in horizons} for m, r in radii.items()}


def test_result_volumes_orderings_and_run_directory(tmp_path):
    """The result layer on hand-made BRT masks (no solve): volumes are node counts x cell
    volume, an ordering that fails is reported, and the run directory holds what the summary says."""
    from rovercore.cases import set_comparison
    from rovercore.cases.set_comparison import case, report

    cfg = set_comparison.quick(set_comparison.SetComparisonConfig(progress=False))
    grid = Grid(cfg.lo, cfg.hi, (21, 11, 8), periodic_dims=2)
    horizons = (0.5, 1.0)
    radii = {"falsified": 1.0, "rovercore": 1.5, "box_crown": 1.6, "box_crown_ibp": 2.0, "box_ibp": 2.5,
             "immrax": 1.2}  # immrax inside rovercore: the one ordering that must be reported as failing
    masks = _nested_masks(grid, horizons, radii)
    volume, ratio, ordering = case.volumes(masks, horizons, grid.cell_volume)
    for m in set_comparison.METHODS:
        assert volume[m] == [float(masks[m][T].sum() * grid.cell_volume) for T in horizons]
        assert ratio[m] == pytest.approx([v / r for v, r in zip(volume[m], volume["rovercore"])])
    outside = {f"{T:g}": {"beyond_margin": 0, "without_margin": 0, "margin": 0.1} for T in horizons}
    res = set_comparison.SetComparisonResult(
        config=cfg, horizons=horizons, volume=volume, ratio_to_rovercore=ratio, ordering=ordering,
        falsified_outside_rovercore=outside, rovercore_nodes_outside_box_crown={"0.5": 0, "1": 0},
        falsifier={"candidates_tried": 0}, grid=grid.describe(), cell_volume=grid.cell_volume, scheme="test scheme",
        answers={m: "test" for m in set_comparison.METHODS}, immrax={}, nn_training={},
        cache={"mpc_labels": "hit", "nn": "hit"}, timings={"total_s": 1.0}, masks=masks)
    assert res.failing_orderings() == {"0.5": ["rovercore<=immrax"], "1": ["rovercore<=immrax"]}
    report.write_run(str(tmp_path), res, grid)
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s == json.loads(json.dumps(res.to_json(), default=str)) and "run_dir" not in s
    assert s["T"] == [0.5, 1.0] and s["obstacle_cylinder_volume"] == pytest.approx(2 * np.pi ** 2)
    assert s["published"]["nnv"][0] == 50.9 and "NOT recomputed" in s["published"]["note"]
    for f in ("summary.json", "brts.nc", "brt_boundaries.png", "volumes.png", "report.html"):
        assert (tmp_path / f).stat().st_size > 0, f
    import xarray as xr

    ds = xr.open_dataset(tmp_path / "brts.nc", engine="h5netcdf")
    for m in set_comparison.METHODS:
        np.testing.assert_allclose(ds[m].sum(("p_x", "p_y", "theta")).values * s["cell_volume"], volume[m])
    lines = res.report_lines()
    assert len(set_comparison.table_rows(s)) == 1 + len(horizons)
    assert any("failing" in line and "rovercore<=immrax" in line for line in lines)
    assert any(line.startswith("   0.5 ") and "27.4" in line for line in lines)  # the published column


@pytest.mark.slow
def test_compare_quick_end_to_end(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from rovercore.cli import app

    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(app, ["compare", "--quick", "--json", "--out", "run"])
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    for key in ("T", "volume", "published", "timings"):
        assert key in s
    assert set(s["volume"]) >= {"rovercore", "box_crown", "box_crown_ibp", "box_ibp", "immrax", "falsified"}
    assert s["T"] == [0.5, 1.0, 1.5, 2.0, 2.5]
    v = {m: np.asarray(x) for m, x in s["volume"].items()}
    cyl = s["obstacle_cylinder_volume"]
    assert np.all(v["falsified"] >= cyl * 0.8)  # the falsifier finds at least the obstacle itself
    assert np.all(v["falsified"] <= v["rovercore"] + 1e-9)
    assert np.all(v["rovercore"] <= v["box_crown"] + 1e-9)
    assert np.all(v["box_crown"] <= v["box_crown_ibp"] + 1e-9)
    assert np.all(v["box_crown_ibp"] <= v["box_ibp"] + 1e-9)
    assert np.all(v["immrax"] > v["rovercore"])
    assert all(o["beyond_margin"] == 0 for o in s["falsified_outside_rovercore"].values())
    assert s["published"]["nnv"][0] == 50.9 and "NOT recomputed" in s["published"]["note"]
    for f in ("summary.json", "brts.nc", "brt_boundaries.png", "volumes.png", "report.html"):
        assert (tmp_path / "run" / f).is_file()
    import xarray as xr

    ds = xr.open_dataset(tmp_path / "run" / "brts.nc", engine="h5netcdf")
    assert ds["rovercore"].shape == (5, 51, 51, 40)
    np.testing.assert_allclose(ds["rovercore"].sum(("p_x", "p_y", "theta")).values * s["cell_volume"],
                               v["rovercore"])
