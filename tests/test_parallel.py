"""rovercore.parallel on Dask: same results as in-process, resume after a kill, failed units
reported by name while the others finish."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from dataclasses import replace

import numpy as np
import pytest

from rovercore import parallel
from rovercore.cases import taxinet

# a small design sweep: 4 x 3 controllers on a coarse 2-D grid
SMALL = replace(taxinet.TaxiNetConfig(), design_n=(4, 3), design_grid=(31, 31), accuracy="medium", progress=False)
BOUND = (1.0, 0.05)


@pytest.fixture(scope="module")
def cluster():
    from dask.distributed import LocalCluster

    c = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None,
                     worker_dashboard_address=None, scheduler_kwargs={"dashboard": False}, silence_logs=40)
    yield c.scheduler_address
    c.close()


@pytest.fixture(scope="module")
def serial_sweep():
    a, b, units = taxinet.design_units(SMALL, BOUND)
    res = parallel.run_units(taxinet.design_unit, units, scheduler="inprocess", progress=False)
    return units, np.concatenate([res.results[u.name]["value_x0"] for u in units])


def test_design_sweep_on_a_cluster_equals_the_serial_run(cluster, serial_sweep, tmp_path):
    units, want = serial_sweep
    res = parallel.run_units(taxinet.design_unit, units, str(tmp_path), key="k", scheduler=cluster, progress=False)
    assert res.ok() and res.scheduler == cluster and len(res.computed) == len(units)
    got = np.concatenate([res.results[u.name]["value_x0"] for u in units])
    np.testing.assert_array_equal(got, want)
    assert np.all(np.isfinite(want)) and np.ptp(want) > 0  # a real sweep, not a constant
    # every unit is on disk with its parameters and the job key
    for u in units:
        with np.load(tmp_path / "units" / f"{u.name}.npz", allow_pickle=False) as z:
            meta = json.loads(str(z["__meta__"]))
            assert meta["key"] == "k" and meta["params"]["gains"] == u.params["gains"]
    # the address from the environment is used by "auto"
    os.environ["DASK_SCHEDULER_ADDRESS"] = cluster
    try:
        res2 = parallel.run_units(taxinet.design_unit, units[:2], scheduler="auto", progress=False)
    finally:
        del os.environ["DASK_SCHEDULER_ADDRESS"]
    assert res2.scheduler == cluster
    np.testing.assert_array_equal(res2.results[units[0].name]["value_x0"], res.results[units[0].name]["value_x0"])


def test_large_unit_arrays_are_scattered_and_give_the_in_process_result(cluster, monkeypatch):
    """Per-state error signals seeding the adversarial search travel as scattered data."""
    import jax.numpy as jnp

    import rovercore as rc
    from rovercore import falsify

    dyn = rc.ControlAffineDynamics(lambda x, t: 0.0 * x, lambda x, t: jnp.eye(1), [-100.0], [100.0])
    ctrl = rc.AnalyticController(lambda xh: -xh, monotone=True)
    fail = lambda x: 1.0 - jnp.abs(x[0])
    states = np.linspace(-0.95, 0.95, 24)[:, None]
    init = -np.sign(states)[:, None, :] * np.ones((24, 100, 1)) * 1.5  # u = -(x + e) pushes outwards
    monkeypatch.setattr(parallel, "_SCATTER_BYTES", 1000)  # each unit's 8 x 100 signal is 3.2 kB
    kw = dict(states_per_unit=8, progress=False, iterations=2, starts=1, init_errors=init)
    here = falsify.in_batches("adversarial", dyn, ctrl, rc.BoxError([1.5]), fail, states, 1.0,
                              scheduler="inprocess", **kw)
    there = falsify.in_batches("adversarial", dyn, ctrl, rc.BoxError([1.5]), fail, states, 1.0, scheduler=cluster,
                               **kw)
    np.testing.assert_array_equal(there.min_l, here.min_l)
    assert here.falsified[np.abs(states[:, 0]) > 0.3].all()  # the seed was used


def test_tiled_nn_bounds_on_a_local_cluster_equal_in_process():
    import jax.numpy as jnp

    from rovercore.bounds.nn_control_set import nn_control_slices
    from rovercore.controllers import MLPController
    from rovercore.grid import Grid

    rng = np.random.default_rng(0)
    sizes = [4, 16, 16, 1]
    ws = [(rng.normal(0, 0.6, (b, a)), rng.normal(0, 0.2, b)) for a, b in zip(sizes[:-1], sizes[1:])]
    net = MLPController(ws, ("relu", "relu", "identity"), 3, (2,))
    grid = Grid([0.0, -2.0, -np.pi], [4.0, 2.0, np.pi], (13, 11, 12), periodic_dims=2)
    ebars = np.array([[0.2, 0.2, 0.05], [0.4, 0.3, 0.1]], np.float32)
    u = (jnp.asarray([-1.0]), jnp.asarray([1.0]))
    args = (net, grid, ebars, *u, "crown", False)
    # the same tiles in-process and on the cluster (float results depend on the batch shape)
    lo1, hi1, _ = nn_control_slices(*args, parallel_options={"scheduler": "inprocess", "tile_cells": 256})
    # rovercore starts and closes the local cluster itself; tiles of 256 cells -> many units
    lo2, hi2, _ = nn_control_slices(*args, parallel_options={"scheduler": "local", "tile_cells": 256})
    np.testing.assert_array_equal(np.asarray(lo1), np.asarray(lo2))
    np.testing.assert_array_equal(np.asarray(hi1), np.asarray(hi2))


def test_a_failing_unit_is_reported_with_its_parameters_and_the_others_finish(cluster, serial_sweep, tmp_path):
    units, want = serial_sweep
    bad = parallel.Unit("design-bad", {**units[0].params, "gains": [[float("nan"), -0.4]]})
    for sched in ("inprocess", cluster):
        res = parallel.run_units(taxinet.design_unit, [units[0], bad, units[1]], str(tmp_path / "x"),
                                 scheduler=sched, retries=1, progress=False)
        assert set(res.failed) == {"design-bad"} and set(res.results) == {units[0].name, units[1].name}
        rep = res.report()["failed"]["design-bad"]
        g = rep["params"]["gains"]
        assert np.isnan(g[0][0]) and g[0][1] == -0.4
        assert "finite" in rep["error"] and "ValueError" in rep["error"]
        with pytest.raises(parallel.UnitFailed, match="design-bad"):
            res.raise_failed()
        np.testing.assert_array_equal(res.results[units[1].name]["value_x0"], want[3:6])


def test_resume_refuses_units_of_another_job(serial_sweep, tmp_path):
    units, _ = serial_sweep
    parallel.run_units(taxinet.design_unit, units[:1], str(tmp_path), key="one", scheduler="inprocess",
                       progress=False)
    with pytest.raises(ValueError, match="another job"):
        parallel.run_units(taxinet.design_unit, units[:1], str(tmp_path), key="two", resume=True,
                           scheduler="inprocess", progress=False)
    with pytest.raises(ValueError, match="unique"):
        parallel.run_units(taxinet.design_unit, [units[0], units[0]], scheduler="inprocess", progress=False)


def test_killed_sweep_resumes_with_only_the_missing_units(serial_sweep, tmp_path):
    """Kill -9 a sweep part-way; --resume computes only the missing units, same table."""
    units, want = serial_sweep
    run_dir = tmp_path / "run"
    script = textwrap.dedent(f"""
        from dataclasses import replace
        from rovercore import parallel
        from rovercore.cases import taxinet
        cfg = replace(taxinet.TaxiNetConfig(), design_n=(4, 3), design_grid=(31, 31), accuracy="medium",
                      progress=False)
        a, b, units = taxinet.design_units(cfg, {BOUND})
        parallel.run_units(taxinet.design_unit, units, {str(run_dir)!r}, key="sweep", scheduler="inprocess",
                           progress=False)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], start_new_session=True)
    udir = run_dir / "units"
    t0 = time.time()
    while time.time() - t0 < 300:
        done = [p for p in udir.glob("*.npz") if ".tmp" not in p.name] if udir.is_dir() else []
        if len(done) >= 2 or proc.poll() is not None:
            break
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done = sorted(p.stem for p in udir.glob("*.npz") if ".tmp" not in p.name)
    assert 1 <= len(done) < len(units), f"kill did not land part-way: {done}"
    res = parallel.run_units(taxinet.design_unit, units, str(run_dir), key="sweep", resume=True,
                             scheduler="inprocess", progress=False)
    assert sorted(res.resumed) == done
    assert sorted(res.computed) == sorted(set(u.name for u in units) - set(done))
    np.testing.assert_array_equal(np.concatenate([res.results[u.name]["value_x0"] for u in units]), want)


def test_cli_resume_needs_out_and_reuses_the_design_units(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from rovercore.cli import app

    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(app, ["taxinet", "--resume", "--quick"])
    assert r.exit_code != 0 and "--resume needs --out" in r.output
    base = ["taxinet", "--quick", "--bounds", "1.0,0.05", "--scheduler", "inprocess",
            "--out", "run", "--json"]
    r1 = CliRunner().invoke(app, base)
    assert r1.exit_code == 0, r1.output
    first = json.loads(r1.stdout)
    os.remove(tmp_path / "run" / "units" / "design-a001.npz")
    r2 = CliRunner().invoke(app, base + ["--resume"])
    assert r2.exit_code == 0, r2.output
    second = json.loads(r2.stdout)
    u = second["design"]["units"]
    assert u["computed"] == 1 and u["resumed"] == u["units"] - 1 >= 2
    assert second["design"]["value_x0"] == first["design"]["value_x0"]
