"""Rover case: deterministic MPC, agreement with scipy, a small run end to end through the API (typed
result, files, report lines, cache) and, slow, `rover --quick` via the CLI with its cached rerun."""

import dataclasses
import json
import os
import re
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import xarray as xr
from scipy.optimize import minimize
from typer.testing import CliRunner

import rovercore as rc
from rovercore import falsify, verification
from rovercore.cases import rover
from rovercore.cases.rover.brts import NN_BOUNDS, controller_control_set
from rovercore.cases.rover.mpc import RoverMPC
from rovercore.cli import app
from rovercore.falsify import trajectories
from rovercore.systems import dubins_car

# the summary's entries, in order (RoverResult.to_json with a run directory)
SUMMARY_KEYS = ["grid", "table_grid", "accuracy", "outside", "max_principle", "brt_volume", "nn_mse", "nn_training",
                "mc", "adversarial", "value_guided", "gap", "exact_range_brt", "solver_path", "counterexamples",
                "nn_nominal", "rollouts", "lights", "cache", "answer", "unstable_solves", "refinement", "config", "timings", "saved",
                "run_dir"]


def test_mpc_is_deterministic_across_batchings_and_matches_scipy():
    mpc = RoverMPC(obstacles=rover.OBSTACLES)
    rng = np.random.default_rng(0)
    X = rng.uniform([0, -5, -np.pi], [20, 5, np.pi], (300, 3)).astype(np.float32)
    u1, c1 = mpc.table(X, batch=300, progress=False)
    u2, c2 = mpc.table(X[::-1], batch=64, progress=False)
    assert np.array_equal(u1, u2[::-1])  # the table itself is identical, bit for bit
    np.testing.assert_allclose(c1, c2[::-1], rtol=1e-5)  # costs: float32 summation order may differ
    J, G = jax.jit(mpc.cost), jax.jit(jax.grad(mpc.cost))
    agree, worse = 0, []
    for i in range(40):
        x0 = jnp.asarray(X[i])
        best = min((minimize(lambda u: float(J(jnp.asarray(u, jnp.float32), x0)), np.full(5, s),
                             jac=lambda u: np.asarray(G(jnp.asarray(u, jnp.float32), x0), float),
                             bounds=[(-1, 1)] * 5, method="L-BFGS-B") for s in (-1.0, 0.0, 1.0)),
                   key=lambda r: r.fun)
        agree += abs(best.x[0] - u1[i]) < 0.05
        worse.append((c1[i] - best.fun) / max(1.0, abs(best.fun)))
    assert agree >= 38
    assert max(worse) < 1e-3  # the batched solver is never meaningfully worse


def test_mpc_nearest_obstacles_is_exact_and_guarded():
    mpc = RoverMPC(obstacles=rover.OBSTACLES)
    rng = np.random.default_rng(1)
    X = rng.uniform([-1, -5.5, -np.pi], [21, 5.5, np.pi], (256, 3)).astype(np.float32)
    u4, c4 = mpc.table(X, progress=False)
    u7, c7 = replace(mpc, nearest_obstacles=7).table(X, progress=False)
    np.testing.assert_allclose(u4, u7, atol=1e-6)
    np.testing.assert_allclose(c4, c7, rtol=1e-6)
    assert float(jnp.max(mpc.truncation_bound(X))) < 1e-9
    # the bound really bounds the dropped terms: full cost minus truncated cost at random sequences
    U = rng.uniform(-1, 1, (256, 5)).astype(np.float32)
    full = jax.vmap(mpc.cost)(jnp.asarray(U), jnp.asarray(X))
    part = jax.vmap(lambda u, x: mpc.cost(u, x, mpc.nearest(x)))(jnp.asarray(U), jnp.asarray(X))
    assert np.all(np.asarray(full - part) <= np.asarray(mpc.truncation_bound(X)) + 1e-4 * np.abs(np.asarray(full)))
    with pytest.raises(ValueError, match="nearest_obstacles"):
        replace(mpc, nearest_obstacles=1).table(X, progress=False)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        mpc.table(np.full((4, 3), np.nan), progress=False)


def check_missions(lights: dict, run_dir: str, goal_radius: float) -> None:
    """The lights runs count the mission only: it ends at the first state within the goal radius
    (or off the grid, or at the duration), and the fractions and segments cover exactly it."""
    with open(os.path.join(run_dir, "lights_runs.json")) as fh:
        runs = json.load(fh)
    ends = set()
    for name, L in lights.items():
        rs = runs[name]
        for r in rs:
            x, e = np.asarray(r["x"], float), r["end_step"]
            d = np.hypot(x[:, 0] - rover.GOAL[0], x[:, 1] - rover.GOAL[1])
            assert r["end"] in ("goal", "left_grid", "duration")
            ends.add(r["end"])
            if r["end"] == "goal":
                assert d[e] <= goal_radius and np.all(d[:e] > goal_radius)
            elif r["end"] == "duration":
                assert np.all(d[:-1] > goal_radius) and e == len(x) - 1
            assert sum(sg["duration"] for sg in r["segments"]) == pytest.approx(r["mission_time_s"])
            assert r["lights_on_fraction"] == pytest.approx(r["lights_on_steps"] / e)
            # collisions are judged on the mission; a contact after the goal is reported apart
            l = np.asarray(jax.vmap(rover.failure)(jnp.asarray(x, jnp.float32)))
            hit = np.where(np.isfinite(l), l <= 0, False)
            assert r["collided"] == bool(hit[:e + 1].any())
            assert r["collided_after_mission"] == bool(hit[e + 1:].any())
        assert L["lights_on_fraction"] == pytest.approx(sum(r["lights_on_steps"] for r in rs) /
                                                        sum(r["end_step"] for r in rs))
        assert sum(L["missions_ended"].values()) == len(rs)
        assert L["collisions"] == sum(r["collided"] for r in rs)
        assert L["collisions_after_mission"] == sum(r["collided_after_mission"] for r in rs)
    # both checked branches occur: runs that reach the goal and runs that last the whole duration
    assert {"goal", "duration"} <= ends, ends


def check_saved(s: dict, run_dir: str, cfg: rover.RoverConfig) -> None:
    """The run directory's data files reload and agree with the summary; the saved error
    signals, replayed on the MPC table, really drive the rover into an obstacle."""
    sv = s["saved"]
    for name in ("mpc", "nn"):
        for T in cfg.horizons:
            v = verification.load(os.path.join(run_dir, sv[f"brt_{name}_T{T:g}"]))
            assert v.horizon == T and not v.exact
            assert v.volume(0.0) == s["brt_volume"][name][f"{T:.1f}"]  # the same float32 values
    f = np.load(os.path.join(run_dir, sv["falsification"]))  # no pickles: allow_pickle stays False
    assert len(f["states"]) == s["mc"]["states"]
    # falsified: min l <= 0 in the loop and confirmed by the independent replay
    assert int(((f["min_l_monte_carlo"] <= 0) & f["confirmed_monte_carlo"]).sum()) == s["mc"]["falsified"]
    assert int(((f["min_l_adversarial"] <= 0) & f["confirmed_adversarial"]).sum()) == s["adversarial"]["falsified"]
    assert int(((f["min_l_monte_carlo_10"] <= 0) & f["confirmed_monte_carlo_10"]).sum()) == \
        s["mc"]["snapshots_falsified"]["10"]
    assert not np.any(f["confirmed_adversarial"] & (f["min_l_adversarial"] > 0))
    idx, errs = f["falsified_index"], f["errors"]
    assert len(idx) >= max(s["adversarial"]["falsified"], 1) and errs.shape[:1] == idx.shape and errs.shape[2] == 3
    meta = json.loads(str(f["meta"]))
    table, hit = rover.mpc_table(cfg)
    assert hit
    dyn = dubins_car(1.0, 1.0)
    replay = jax.jit(jax.vmap(lambda x0, e: falsify.simulate(dyn, table, rover.failure, x0, e, meta["dt"])[0]))
    m = np.asarray(replay(jnp.asarray(f["states"][idx]), jnp.asarray(errs)))
    assert np.all(m <= 0), m.max()
    # and independently: float64 RK4 with substeps, admissibility on a dense sampling of each piece
    T = float(meta["horizon"])
    rep = falsify.replay(dyn, table, rc.GrowingBoxError(meta["error_rate"]), rover.failure, f["states"][idx], errs,
                         dt=meta["dt"], horizon=T)
    assert rep.confirmed.all() and np.all(rep.min_l <= -rep.margin)
    # the error stays in its box: |e_k| <= rate * t_k at the step's start
    t = np.arange(errs.shape[1]) * meta["dt"]
    assert np.all(np.abs(errs) <= np.asarray(meta["error_rate"]) * t[:, None] + 1e-6)
    for name in s["lights"]:
        ds = xr.load_dataset(os.path.join(run_dir, sv[f"lights_{name}"]), engine="h5netcdf")
        d, v_on = ds["lights_off_duration"].values, ds["lights_on_value"].values
        taus = json.loads(ds.attrs["taus"])
        assert set(np.unique(d).tolist()) <= {0.0, *taus} and (d > 0).any()
        assert np.all(d[v_on <= 0] == 0)  # inside the lights-on BRT no lights-off time is safe


def check_stage_lines(stderr: str, stages=("mpc table", "nn training", "monte carlo", "adversarial", "lights")) -> None:
    """Every stage's time is printed as it finishes (on stderr)."""
    for stage in stages:
        assert re.search(rf"(?:^|\r)  {stage}: \d+\.\d s$", stderr, re.M), (stage, stderr[-2000:])


def check_falsifiers_and_rollouts(s: dict) -> None:
    """Soundness of the BRT against every falsifier and the start rollouts; the counts agree."""
    for name in ("mc", "value_guided", "adversarial"):
        assert s[name]["falsified_outside_brt"] == 0, name  # soundness
    assert s["adversarial"]["falsified"] >= s["mc"]["falsified"]
    assert s["adversarial"]["falsified"] >= s["value_guided"]["falsified"]
    assert s["value_guided"]["falsified"] >= max(s["value_guided"]["guides"].values())
    for g in [s["gap"]] + ([s["exact_range_brt"]["gap"]] if s["exact_range_brt"] else []):
        assert g["reached_by_solver_model"] + g["not_reached_by_solver_model"] == g["brt_not_falsified"]
        h = g["cell_hull"]
        assert h["reached_only_by_cell_hull"] + h["not_reached_by_cell_hull"] == g["not_reached_by_solver_model"]
    assert set(s["counterexamples"]) == {"mpc", "nn"}
    for name in ("mpc", "nn"):
        rs = s["rollouts"][name]
        assert len(rs) == 6 and s["counterexamples"][name] == sum(r["confirmed"] for r in rs)
        for r in rs:
            assert r["collided"] == (r["min_l"] <= 0) and (r["collided"] or not r["confirmed"])
            # a confirmed collision starts inside the BRT (up to the grid margin)
            assert not r["confirmed"] or r["value_x0"] <= s["adversarial"]["margin"]


# a run small enough for the default suite: a coarse grid and few programs to compile (their compiles
# dominate): no exact-range guide and no lights policy (the quick run below has both); dt = 0.2 s is
# past the numba kernel's |w| dt <= 0.1, so Monte Carlo runs on JAX here (the quick run below and
# test_cpu_rollouts cover the kernel)
SMALL = dict(grid=(17, 17, 12), time_slices=3, horizons=(1.0, 2.0), accuracy="low", nn_hidden=(8, 8), nn_epochs=1,
             nn_dagger_rounds=0, dt=0.2, mc_states=12, mc_samples=10, adversarial_iterations=2,
             exact_range_guide=False, lights=False, nominal_duration=2.0)


def check_refinement(s, result, run_dir):
    """The refinement's counts on the run's grid: every node in one class, the slice's falsified
    states counted by their grid class and none of them "safe", its files written."""
    r = s["refinement"]
    n = r["counts"]
    assert sum(n.values()) == int(np.prod(s["grid"]["shape"]))
    assert n["safe"] > 0 and n["unsafe"] + n["unresolved"] > 0
    ref = result.refinement.refinement
    assert n["safe"] == int((ref.classes == 1).sum())
    # "safe" is at most the coarse grid's own safe set beyond its margin
    v0, m0 = ref.values[0], ref.margins[0]
    assert np.all(v0[ref.classes == 1] > m0[ref.classes == 1])
    best = result.falsifiers.best
    assert r["soundness"]["falsified"] == int(best.falsified.sum())
    assert r["soundness"]["falsified_in_safe"] == 0
    assert sum(r["slice_states"].values()) == len(result.falsifiers.states)
    for f in ("refinement.png", "refinement.npz", "refinement.json"):
        assert os.path.isfile(os.path.join(run_dir, f)), f
    with open(os.path.join(run_dir, "report.html")) as fh:
        assert "Three-valued verdict by refinement" in fh.read()


def test_small_run_end_to_end(tmp_path, capfd):
    """run() composes the stages into a RoverResult whose to_json() is the summary (also in
    summary.json), whose report_lines() are the CLI's, and whose files reload and agree."""
    # one refinement factor (two grids: the classes without the convergence order) keeps it light
    cfg = replace(rover.quick(), **SMALL, cache_dir=str(tmp_path / "cache"), scheduler="inprocess", refine=(1.5,))
    run_dir = str(tmp_path / "run")
    result = rover.run(cfg, out=run_dir)
    check_stage_lines(capfd.readouterr().err, ("mpc table", "nn training", "monte carlo", "adversarial",
                                               "solver model", "counterexamples"))
    assert isinstance(result, rover.RoverResult) and result.run_dir == run_dir
    s = result.to_json()
    assert list(s) == SUMMARY_KEYS and s["run_dir"] == run_dir
    with open(os.path.join(run_dir, "summary.json")) as fh:
        on_disk = json.load(fh)
    assert on_disk == json.loads(json.dumps({k: v for k, v in s.items() if k != "run_dir"}, default=str))
    assert s["config"] == dataclasses.asdict(cfg) and s["grid"]["shape"] == [17, 17, 12]
    # the typed stages behind the summary
    for name in ("mpc", "nn"):
        vols = s["brt_volume"][name]
        assert list(vols) == ["1.0", "2.0"] and 0 < vols["1.0"] <= vols["2.0"]
        assert vols["2.0"] == result.brts[name].verifications[2.0].volume(0.0)
        assert s["answer"][name] == result.brts[name].control_set.method
    assert s["unstable_solves"] == []
    assert s["value_guided"]["guides"].keys() == {"reported_brt"} and s["exact_range_brt"] is None
    assert s["solver_path"] is None or s["solver_path"]["brt"] == "reported"
    assert s["mc"]["samples"] == 10 and set(s["mc"]["snapshots_falsified"]) == {"10"}
    assert s["mc"]["states"] == len(result.falsifiers.states) and "jax" in s["mc"]["method"]
    check_falsifiers_and_rollouts(s)
    assert s["lights"] == {} and result.lights == {}
    for f in ("report.html", "summary.json", "brts.png", "counterexamples.png", "monte_carlo.png", "nn_bounds.png"):
        assert os.path.isfile(os.path.join(run_dir, f)), f
    assert not os.path.exists(os.path.join(run_dir, "lights_runs.json"))
    check_saved(s, run_dir, cfg)
    check_refinement(s, result, run_dir)
    # what the CLI prints
    lines = result.report_lines()
    refined = result.refinement.refinement.report_lines()
    assert lines[-2 - len(refined):-2] == refined
    lines = lines[:-2 - len(refined)] + lines[-2:]
    assert len(lines) == 2 + 3 + 1 + 3
    assert lines[0].startswith("MPC BRT volume (m^2 rad): T=1.0: ") and s["answer"]["mpc"] in lines[0]
    assert lines[2] == (f"mc: {s['mc']['falsified']}/{s['mc']['states']} states falsified, 0 outside the BRT "
                        f"(margin {s['mc']['margin']:.3f}), {s['mc']['brt_not_falsified']} BRT states not falsified")
    assert lines[-2].startswith("timings: mpc_table_s ") and "report_s" in lines[-2]
    assert lines[-1] == f"results: {run_dir}/report.html, {run_dir}/summary.json and the PNG figures there"
    # the cached artefacts are found again: the table, the network and its control set
    assert s["cache"] == {"mpc_table": "computed", "nn": "computed", "control_set_nn": "computed"}
    table, hit = rover.mpc_table(cfg)
    assert hit and np.array_equal(np.asarray(table.table), np.asarray(result.expert.controller.table))
    net, report, hit = rover.nn_policy(cfg, table)
    assert hit and report == s["nn_training"]
    cs, hit = controller_control_set(cfg, result.problem, "nn", net.with_bounds(**NN_BOUNDS), None, cached=True)
    assert hit and np.array_equal(np.asarray(cs.lo), np.asarray(result.brts["nn"].control_set.lo))


@pytest.mark.slow  # minutes: the whole `rover --quick` (the acceptance run) and its cached rerun
def test_quick_cli_end_to_end(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(app, ["rover", "--quick", "--json", "--out", "run", "--scheduler", "inprocess"])
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    # with --json too, every stage's time is printed as it finishes (on stderr)
    check_stage_lines(res.stderr)
    assert list(s) == SUMMARY_KEYS
    for key in ("brt_volume", "mc", "adversarial", "counterexamples", "lights", "nn_mse", "timings"):
        assert key in s, key
    assert set(s["brt_volume"]) == {"mpc", "nn"} and set(s["brt_volume"]["nn"]) == {"1.0", "2.0", "3.0", "4.0", "5.0"}
    for v in s["brt_volume"].values():  # the tube grows with the horizon
        vs = [v[k] for k in ("1.0", "2.0", "3.0", "4.0", "5.0")]
        assert vs[0] > 0 and all(b >= a for a, b in zip(vs, vs[1:])), vs
    for k in ("states", "falsified", "falsified_outside_brt", "brt_not_falsified"):
        assert k in s["mc"] and k in s["adversarial"]
    assert s["mc"]["samples"] == 100 and s["adversarial"]["iterations"] > 0
    assert "numba" in s["mc"]["method"]  # the rover's Monte Carlo runs on the CPU kernel (mc_kernel)
    assert s["mc"]["falsified_outside_brt"] == 0 and s["adversarial"]["falsified_outside_brt"] == 0  # soundness
    assert s["unstable_solves"] == [] and s["max_principle"]  # no solve blew up (the seam limiter is on)
    assert s["adversarial"]["falsified"] >= s["mc"]["falsified"]
    # the value-guided run keeps the better of its two guides per state; the adversarial search
    # starts from it; the exact-range control set gives a smaller BRT than the touched cells
    vg = s["value_guided"]
    assert set(vg["guides"]) == {"reported_brt", "exact_range_brt"} and vg["falsified"] >= max(vg["guides"].values())
    assert s["adversarial"]["falsified"] >= vg["falsified"]
    ex = s["exact_range_brt"]
    assert ex["volume"] < s["brt_volume"]["mpc"]["5.0"] and 0 <= ex["unfalsified_outside_it"] <= ex["unfalsified"]
    # the unfalsified BRT states split by whether the solver's own model reaches failure from them;
    # the model reaches all but a few of the falsified states too
    for g in (s["gap"], ex["gap"]):
        assert g["reached_by_solver_model"] + g["not_reached_by_solver_model"] == g["brt_not_falsified"]
        assert g["falsified_not_reached_by_solver_model"] <= 0.1 * s["adversarial"]["falsified"]
        # the cell hull allows more than the interpolated boxes: it splits what they do not reach
        h = g["cell_hull"]
        assert h["reached_only_by_cell_hull"] + h["not_reached_by_cell_hull"] == g["not_reached_by_solver_model"]
        assert h["reaches"] >= g["solver_model_reaches"] - 0.01 * s["mc"]["states"]
    assert s["gap"]["brt_not_falsified"] <= s["adversarial"]["brt_not_falsified"]
    # the solver-model path from the deepest unfalsified state: a BRT state with no falsified
    # trajectory, whose counts are consistent (the steps outside the range precede the minimum)
    sp = s["solver_path"]
    assert sp["brt"] == "exact_range" and sp["V"] <= 0 and sp["falsifiers_min_l"] > 0
    for b in ("cell_hull", "interpolated"):
        assert 0 <= sp[b]["outside_steps"] <= sp[b]["steps_to_min"] and sp[b]["max_excess"] >= 0
        assert (sp[b]["outside_steps"] > 0) == (sp[b]["max_excess"] > 1e-3)
    assert set(s["counterexamples"]) == {"mpc", "nn"}
    # counterexamples are real: a rollout that collides has min l <= 0 on the simulated trajectory
    for name in ("mpc", "nn"):
        rs = s["rollouts"][name]
        assert s["counterexamples"][name] == sum(r["confirmed"] for r in rs)
        for r in rs:
            assert r["collided"] == (r["min_l"] <= 0) and (r["collided"] or not r["confirmed"])
        # soundness on the starts: a confirmed collision starts inside the BRT (up to the grid margin).
        # (every quick-run start lies in the BRT and collides, so a "safe start never collides"
        # check would test nothing here; this one applies to all six)
        hits = [r for r in rs if r["confirmed"]]
        assert hits and all(r["value_x0"] <= s["adversarial"]["margin"] for r in hits)
    # the NN reaches the goal under perfect estimation without touching an obstacle, and the
    # lights policy (worst-case errors while the lights are off) never collides
    assert s["nn_nominal"]["collisions"] == 0 and s["nn_nominal"]["reached_goal"] == 6
    assert s["lights"]["mpc"]["collisions"] == 0 and s["lights"]["nn"]["collisions"] == 0
    for name in ("mpc", "nn"):
        assert 0.0 < s["lights"][name]["lights_on_fraction"] < 1.0
    # the 10 s runs from starts 3-5 (x = 12-14 m) reach the goal: there their missions end
    check_missions(s["lights"], "run", rover.RoverConfig().goal_radius)
    assert all(s["lights"][n]["missions_ended"].get("goal", 0) >= 3 for n in ("mpc", "nn"))
    assert s["nn_mse"] > 0 and s["timings"]["total_s"] > 0
    for f in ("report.html", "summary.json", "brts.png", "counterexamples.png", "monte_carlo.png", "lights.png",
              "lights_runs.json", "nn_bounds.png", "solver_path.png"):
        assert os.path.isfile(os.path.join("run", f)), f
    check_saved(s, "run", rover.quick())
    # the rerun with the same config reads the MPC table, the NN and its control set from the
    # cache (runs/cache under the working directory) and gives the same answer
    assert s["cache"] == {"mpc_table": "computed", "nn": "computed", "control_set_nn": "computed"}
    res2 = CliRunner().invoke(app, ["rover", "--quick", "--json", "--out", "run2", "--scheduler", "inprocess"])
    assert res2.exit_code == 0, res2.output
    s2 = json.loads(res2.stdout)
    assert s2["cache"] == {"mpc_table": "hit", "nn": "hit", "control_set_nn": "hit"}
    assert s2["brt_volume"] == s["brt_volume"] and s2["nn_mse"] == s["nn_mse"]
    assert s2["mc"] == s["mc"] and s2["counterexamples"] == s["counterexamples"]


@pytest.mark.slow  # ~6 min on 2 cores: the full default MPC table and NN training (with DAgger)
def test_full_default_nn_reaches_the_goal_without_collision(tmp_path):
    cfg = rover.RoverConfig(cache_dir=str(tmp_path), progress=False)
    table, _ = rover.mpc_table(cfg)
    net, rep, _ = rover.nn_policy(cfg, table)
    assert len(rep["rounds"]) == cfg.nn_dagger_rounds and rep["val_mse"] < rep["initial"]["val_mse"]
    xs = trajectories(dubins_car(1.0, 1.0), net, np.asarray(rover.STARTS), cfg.nominal_duration, cfg.dt)
    ls = np.asarray(jax.vmap(jax.vmap(rover.failure))(jnp.asarray(xs, jnp.float32)))
    for x, l in zip(xs, ls):
        d = np.hypot(x[:, 0] - rover.GOAL[0], x[:, 1] - rover.GOAL[1])
        assert d.min() <= cfg.goal_radius  # reaches the goal ...
        assert l[:np.argmax(d <= cfg.goal_radius) + 1].min() > 0  # ... without touching an obstacle


@pytest.mark.slow  # minutes: `rover --quick --refine 1.5` (three grids, 41x41x32 up to 91x91x72)
def test_quick_cli_refine(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(app, ["rover", "--quick", "--json", "--out", "run", "--scheduler", "inprocess",
                                   "--refine", "1.5"])
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    r = s["refinement"]
    assert r["factors"] == [1.5, 2.25] and [g["shape"] for g in r["grids"]] == [[41, 41, 32], [61, 61, 48],
                                                                                 [91, 91, 72]]
    n = r["counts"]
    assert sum(n.values()) == 41 * 41 * 32 and min(n.values()) > 0
    # no falsified state of the slice is "safe"; the falsifiers' count is the refinement's
    assert r["soundness"]["falsified_in_safe"] == 0
    assert r["soundness"]["falsified"] >= max(s[k]["falsified"] for k in ("mc", "value_guided", "adversarial"))
    assert sum(r["slice_states"].values()) == s["mc"]["states"]
    for f in ("refinement.png", "refinement.npz", "refinement.json"):
        assert os.path.isfile(os.path.join("run", f)), f
    print(json.dumps({"counts": n, "volumes": r["volumes"], "convergence": r["convergence"],
                      "soundness": r["soundness"], "slice_states": r["slice_states"],
                      "refinement_s": s["timings"]["refinement_s"], "total_s": s["timings"]["total_s"]}))
