"""Rover case: deterministic MPC, agreement with scipy, a tiny run (cache), `rover --quick` via the CLI."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rovercore.cases import rover
from rovercore.controllers.mpc import RoverMPC


def test_mpc_is_deterministic_across_batchings_and_matches_scipy():
    from scipy.optimize import minimize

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
    from dataclasses import replace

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


TINY = dict(grid=(25, 25, 16), horizons=(1.0, 2.0), time_slices=9, nn_hidden=(32, 32), nn_epochs=5,
            nn_dagger_rounds=1, nn_dagger_starts=50, nn_dagger_epochs=2, nn_dagger_horizon=4.0, mc_states=5,
            mc_samples=10, adversarial_iterations=10, dt=0.05, lights_taus=(1.0, 2.0), lights_duration=4.0,
            progress=False)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    cache = tmp_path_factory.mktemp("cache")
    cfg = rover.RoverConfig(cache_dir=str(cache), **TINY)
    first = rover.run(cfg, out=str(tmp_path_factory.mktemp("run") / "r"))
    second = rover.run(cfg)
    return first, second


def test_tiny_run_keys_soundness_and_cache(tiny):
    first, second = tiny
    for key in ("brt_volume", "mc", "adversarial", "nn_mse", "timings"):
        assert key in first
    assert set(first["brt_volume"]) == {"mpc", "nn"} and set(first["brt_volume"]["mpc"]) == {"1.0", "2.0"}
    assert first["mc"]["falsified_outside_brt"] == 0 and first["adversarial"]["falsified_outside_brt"] == 0
    v = first["brt_volume"]["mpc"]
    assert v["2.0"] >= v["1.0"] > 0
    assert first["cache"] == {"mpc_table": "computed", "nn": "computed", "control_set_nn": "computed"}
    assert second["cache"] == {"mpc_table": "hit", "nn": "hit", "control_set_nn": "hit"}
    assert second["brt_volume"] == first["brt_volume"]
    # the run directory: report, figures (NN bounds + nominal rollouts, MC, lights), results
    import os

    for f in ("report.html", "summary.json", "brts.png", "counterexamples.png", "nn_bounds.png", "monte_carlo.png",
              "lights.png", "lights_runs.json"):
        assert os.path.isfile(os.path.join(first["run_dir"], f)), f
    nom = first["nn_nominal"]
    assert 0 <= nom["reached_goal"] <= 6 and 0 <= nom["collisions"] <= 6
    # counterexamples are real: a rollout that collides has min l <= 0 on the simulated trajectory
    for name in ("mpc", "nn"):
        rs = first["rollouts"][name]
        assert first["counterexamples"][name] == sum(r["collided"] for r in rs)
        for r in rs:
            assert r["collided"] == (r["min_l"] <= 0)
            if r["value_x0"] > 0.3:  # clearly safe start: the worst case must not collide
                assert not r["collided"]


def check_missions(lights: dict, run_dir: str, goal_radius: float) -> None:
    """The lights runs count the mission only: it ends at the first state within the goal radius
    (or off the grid, or at the duration), and the fractions and segments cover exactly it."""
    import json
    import os

    with open(os.path.join(run_dir, "lights_runs.json")) as fh:
        runs = json.load(fh)
    for name, L in lights.items():
        rs = runs[name]
        for r in rs:
            x, e = np.asarray(r["x"], float), r["end_step"]
            d = np.hypot(x[:, 0] - rover.GOAL[0], x[:, 1] - rover.GOAL[1])
            assert r["end"] in ("goal", "left_grid", "duration")
            if r["end"] == "goal":
                assert d[e] <= goal_radius and np.all(d[:e] > goal_radius)
            elif r["end"] == "duration":
                assert np.all(d[:-1] > goal_radius) and e == len(x) - 1
            assert sum(sg["duration"] for sg in r["segments"]) == pytest.approx(r["mission_time_s"])
            assert r["lights_on_fraction"] == pytest.approx(r["lights_on_steps"] / e)
        assert L["lights_on_fraction"] == pytest.approx(sum(r["lights_on_steps"] for r in rs) /
                                                        sum(r["end_step"] for r in rs))
        assert sum(L["missions_ended"].values()) == len(rs)


def test_tiny_lights_policy(tiny):
    first, _ = tiny
    for name in ("mpc", "nn"):
        lp = first["lights"][name]
        # on this very coarse grid (25 x 25 x 16) the BRTs carry a large numerical error, so
        # the no-collision claim is not asserted here (see the issue notes); the policy must
        # run, report, and really switch the lights off for part of the time
        assert isinstance(lp["collisions"], int) and isinstance(lp["always_on_collisions"], int)
        assert 0.0 < lp["lights_on_fraction"] < 1.0
    check_missions(first["lights"], first["run_dir"], rover.RoverConfig().goal_radius)


# ~2 min on 2 cores: the whole `rover --quick` (the acceptance run), in the default suite
def test_quick_cli_end_to_end(tmp_path, monkeypatch):
    import json
    import os

    from typer.testing import CliRunner

    from rovercore.cli import app

    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(app, ["rover", "--quick", "--json", "--out", "run", "--scheduler", "inprocess"])
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    for key in ("brt_volume", "mc", "adversarial", "counterexamples", "lights", "nn_mse", "timings"):
        assert key in s, key
    assert set(s["brt_volume"]) == {"mpc", "nn"} and set(s["brt_volume"]["nn"]) == {"1.0", "2.0", "3.0", "4.0", "5.0"}
    for k in ("states", "falsified", "falsified_outside_brt", "brt_not_falsified"):
        assert k in s["mc"] and k in s["adversarial"]
    assert s["mc"]["samples"] == 100 and s["adversarial"]["iterations"] > 0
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
    for f in ("report.html", "summary.json", "brts.png", "monte_carlo.png", "lights.png", "nn_bounds.png",
              "solver_path.png"):
        assert os.path.isfile(os.path.join("run", f)), f


@pytest.mark.slow  # ~6 min on 2 cores: the full default MPC table and NN training (with DAgger)
def test_full_default_nn_reaches_the_goal_without_collision(tmp_path):
    from rovercore.falsify import trajectories
    from rovercore.systems import dubins_car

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
