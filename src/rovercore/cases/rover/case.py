"""Rover navigation in the dark (paper section 6.2, REFERENCE 2.2) -- first part.

Dubins rover (v = 1 m/s, |w| <= 1 rad/s) on [0, 20] x [-5, 5] x [-pi, pi) (theta
periodic), seven circular obstacles (l = min distance minus radius), horizon 5 s,
perception error with the lights off growing as (0.1, 0.1, 0.02) t.

This module computes: the MPC expert's table (batched JAX solver, deterministic, on
the grid extended by the largest error), the imitation NN (2 x 128 ReLU on
(p_x, p_y, sin theta, cos theta)), both control sets on the state-time grid, the BRTs
for T = 1..5 s with their volumes, a Monte Carlo baseline and the adversarial
falsifier on the theta = 0 slice with soundness counts, worst-case rollouts from the six
start states, NN rollouts under perfect estimation, and the lights policy (one BRT per
lights-off horizon, simulated as one compiled scan). Figures and the HTML report are in
``rover_report``. Expensive artefacts are cached by a hash of everything they depend on;
the lights horizons, NN bound tiles and falsifier batches are units of
``rovercore.parallel`` (resumable).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, replace

import jax.numpy as jnp
import numpy as np

from .. import cache
from ...controllers import MLPController, TabulatedController
from .mpc import RoverMPC
from ...perception import GrowingBoxError
from ...failure_sets import Discs
from ...grid import Grid
from ...systems import dubins_car

__all__ = ["RoverConfig", "run", "quick"]

# REFERENCE 2.2: "Leaving the domain is not failure." The rover's problem ends a run that
# leaves [0, 20] x [-5, 5] safely, so every solve here uses verify(outside="exit"): the
# boundary stays extrapolated and what happens outside the domain is not modelled (a rover
# that leaves and would come back into an obstacle is not seen; the problem excludes it).
OUTSIDE = "exit"

OBSTACLES = ((3.0, 2.0, 1.0), (6.0, -1.0, 0.3), (9.0, 0.8, 0.5), (12.0, -1.5, 0.7), (14.0, 1.0, 0.4),
             (17.0, -0.5, 0.6), (18.5, 1.5, 0.4))
GOAL = (20.0, 0.0)
STARTS = ((4.00, 0.50, 0.0), (4.35, 1.57, 0.0), (12.14, 0.77, 0.0), (14.30, -0.55, 0.0), (13.89, 3.56, 0.0),
          (9.60, 2.30, 0.0))


@dataclass(frozen=True)
class RoverConfig:
    grid: tuple[int, int, int] = (100, 100, 100)
    lo: tuple[float, float, float] = (0.0, -5.0, -np.pi)
    hi: tuple[float, float, float] = (20.0, 5.0, np.pi)
    horizons: tuple[float, ...] = (1.0, 2.0, 3.0, 4.0, 5.0)
    error_rate: tuple[float, float, float] = (0.1, 0.1, 0.02)
    time_slices: int = 100
    accuracy: str = "very_high"
    # the MPC table's control set jumps from "turn left" to "turn right" near theta = +-pi; there
    # the high-order schemes broke the discrete maximum principle and V fell exponentially
    # (-1e7 within 3 s on 100^3). The limiter keeps each step within the old neighbourhood range
    # (SolverSettings.max_principle). (First order is stable too, but its diffusion shrinks the
    # BRT until the quick run's falsifiers break states outside it.)
    max_principle: bool = True
    nn_hidden: tuple[int, int] = (128, 128)
    nn_epochs: int = 60
    # DAgger (controllers.training.dagger): rounds of NN closed-loop states labelled by the table
    nn_dagger_rounds: int = 3
    nn_dagger_starts: int = 2000  # random starts per round (plus the six start states)
    nn_dagger_epochs: int = 10  # epochs per round, on all data so far
    nn_dagger_horizon: float = 10.0  # s of each closed-loop rollout, sampled every 0.05 s
    # the states of a rollout up to its first collision enter this many extra times: the NN's
    # failures are where it averaged the table's left/right decisions into "straight on"
    nn_dagger_failure_weight: int = 5
    mc_states: int = 100  # per axis on the theta = 0 slice
    mc_samples: int = 10_000
    adversarial_iterations: int = 60
    # starts besides the value-guided one: zero, then random signals. (Quick run: 29 of 140
    # states falsified with 1, 2 or 4: the random starts found nothing the seed did not.)
    adversarial_starts: int = 1
    # the value-guided falsifier also follows V of the table's exact-range control set (sharper
    # than the reported BRT's; its BRT is a diagnostic of the grid's conservatism, not the answer)
    exact_range_guide: bool = True
    dt: float = 0.01
    lights: bool = True
    lights_taus: tuple[float, ...] = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5, 5.0)
    lights_duration: float = 20.0
    nominal_duration: float = 30.0  # NN rollouts under perfect estimation (s)
    goal_radius: float = 0.5  # m: a rollout that comes this close to the goal reaches it
    nn_figure_time: float = 1.5  # s: the time slice of the NN bound figure (the paper's)
    exact_counterexamples: bool = True  # MPC: the table's extreme nodes (exact provenance), not corners + search
    cache_dir: str | None = "runs/cache"
    seed: int = 0
    # where the units run (rovercore.parallel): "auto", "inprocess", "local" or an address
    scheduler: str = "auto"
    resume: bool = False  # reuse the finished units in the run directory
    progress: bool = True


def quick(config: RoverConfig = RoverConfig()) -> RoverConfig:
    return replace(config, grid=(41, 41, 32), time_slices=26, nn_hidden=(128, 128), nn_epochs=30, mc_states=12,
                   nn_dagger_epochs=4,
                   mc_samples=100, adversarial_iterations=25, dt=0.02, lights_taus=(1.0, 2.0, 3.0, 4.0, 5.0),
                   lights_duration=10.0, exact_counterexamples=False)


# l(x): signed distance to the nearest obstacle (m); a typed set, so Monte Carlo can use its geometry
failure = Discs(OBSTACLES)


def _grids(cfg: RoverConfig):
    grid = Grid(cfg.lo, cfg.hi, cfg.grid, periodic_dims=2)
    emax = np.asarray(cfg.error_rate) * max(cfg.horizons)
    m = [int(np.ceil(emax[k] / grid.spacing[k] - 1e-6)) + 1 for k in range(2)]
    tg = Grid([cfg.lo[0] - m[0] * grid.spacing[0], cfg.lo[1] - m[1] * grid.spacing[1], cfg.lo[2]],
              [cfg.hi[0] + m[0] * grid.spacing[0], cfg.hi[1] + m[1] * grid.spacing[1], cfg.hi[2]],
              [cfg.grid[0] + 2 * m[0], cfg.grid[1] + 2 * m[1], cfg.grid[2]], periodic_dims=2)
    return grid, tg


_key = cache.key


def _cached(cfg: RoverConfig, name: str, key: str, compute, save, load):
    return cache.cached(cfg.cache_dir, name, key, compute, save, load)


_save_npz = cache.save_npz


def mpc_table(cfg: RoverConfig):
    """The MPC's first control on the extended table grid (cached)."""
    _, tg = _grids(cfg)
    mpc = RoverMPC(obstacles=OBSTACLES)
    key = _key("mpc", asdict(mpc), tg.describe())

    def compute():
        u, c = mpc.table(tg.states(np.float32).reshape(-1, 3), progress=cfg.progress)
        return {"u": u.reshape(tg.shape), "cost": c.reshape(tg.shape)}

    arrs, hit = _cached(cfg, "mpc", key, compute, lambda a, p: _save_npz(a, p),
                        lambda p: dict(np.load(p, allow_pickle=False)))
    return TabulatedController(tg, arrs["u"], name="MPC table"), hit


def _control_set(cfg: RoverConfig, name, ctrl, err, grid, times, dyn, out):
    """(ControlSet, cache hit). The NN's (CROWN per cell + window) is cached by a hash of the
    network, the error, the grid and the times; a table's is recomputed: a few seconds,
    against 800 MB of npz on 100^3 x 100 slices (and its provenance refers to the table)."""
    from ...bounds.control_set import control_set, from_arrays, to_arrays

    nn_method, nn_bound = "cells", "crown"

    def compute():
        return control_set(ctrl, err, grid, times, dynamics=dyn, nn_method=nn_method, nn_bound=nn_bound,
                           progress=cfg.progress, parallel=_parallel(cfg, out))

    if isinstance(ctrl, TabulatedController):
        return compute(), False
    key = _key("rover-control-set", name, _fingerprint(ctrl), cfg.error_rate, grid.describe(),
               np.asarray(times), [dyn.u_lo, dyn.u_hi], nn_method, nn_bound)
    return _cached(cfg, f"control-set-{name}", key, compute, lambda c, p: _save_npz(to_arrays(c), p),
                   lambda p: from_arrays(np.load(p, allow_pickle=False)))


def nn_policy(cfg: RoverConfig, table: TabulatedController):
    """The NN imitation of the MPC table: a fit to the table's nodes, then DAgger rounds on
    the states the NN's own closed loop (perfect estimation) visits, labelled by the table."""
    import jax

    from ...controllers.training import dagger
    from ...falsify import trajectories

    key = _key("nn", cfg.nn_hidden, cfg.nn_epochs, cfg.seed, np.asarray(table.table), cfg.nn_dagger_rounds,
               cfg.nn_dagger_starts, cfg.nn_dagger_epochs, cfg.nn_dagger_horizon, cfg.nn_dagger_failure_weight, cfg.lo, cfg.hi)
    report = {}
    dyn = dubins_car(1.0, 1.0)
    tlo, thi = np.asarray(table.grid.lo), np.asarray(table.grid.hi)

    def visit(net, r):
        rng = np.random.default_rng([cfg.seed, 7, r])
        x0 = rng.uniform(cfg.lo, cfg.hi, (cfg.nn_dagger_starts, 3)).astype(np.float32)
        x0 = x0[np.asarray(jax.vmap(failure)(jnp.asarray(x0))) > 0]
        x0 = np.concatenate([x0, np.asarray(STARTS, np.float32)])
        tr = trajectories(dyn, net, x0, cfg.nn_dagger_horizon, 0.05)[:, 1:]
        ls = np.asarray(jax.vmap(jax.vmap(failure))(jnp.asarray(tr)))
        first = np.where(np.any(ls <= 0, 1), np.argmax(ls <= 0, 1), -1)
        k = np.arange(tr.shape[1])
        near = (first[:, None] >= 0) & (k[None] <= first[:, None])
        xs = np.concatenate([tr.reshape(-1, 3)] + [tr[near]] * cfg.nn_dagger_failure_weight)
        xs = np.asarray(table.grid.wrap(xs[np.all(np.isfinite(xs), 1)]))
        keep = np.all((xs[:, :2] >= tlo[:2]) & (xs[:, :2] <= thi[:2]), 1)  # the table's domain
        return xs[keep]

    def compute():
        X = table.grid.states(np.float32).reshape(-1, 3)
        label = jax.jit(jax.vmap(lambda tab, x: table.grid.interpolate(tab, x, out_of_bounds="nan"), (None, 0)))
        expert = lambda S: np.asarray(label(table.table, jnp.asarray(S)))
        net, rep = dagger(expert, X, np.asarray(table.table).reshape(-1, 1), visit, rounds=cfg.nn_dagger_rounds,
                          round_epochs=cfg.nn_dagger_epochs, seed=cfg.seed, progress=cfg.progress,
                          hidden=cfg.nn_hidden, periodic_inputs=(2,), epochs=cfg.nn_epochs, batch_size=1024,
                          u_lo=[-1.0], u_hi=[1.0], name="NN imitation of the MPC")
        report.update(rep)
        return net

    def save(net, path):
        net.save(path + ".npz")
        with open(path + ".json", "w") as fh:
            json.dump(report, fh)

    def load(path):
        report.update(json.load(open(path + ".json")))
        return MLPController.load(path + ".npz")

    path_probe = None if cfg.cache_dir is None else os.path.join(cfg.cache_dir, f"nn-{key}")
    if path_probe and os.path.exists(path_probe + ".npz"):
        return load(path_probe), report, True
    net = compute()
    if path_probe:
        os.makedirs(cfg.cache_dir, exist_ok=True)
        save(net, path_probe)
    return net, report, False


def run(cfg: RoverConfig = RoverConfig(), out: str | None = None) -> dict:
    import rovercore as rc
    from . import consistency
    from ... import falsify

    t_all = time.perf_counter()
    timings = {}
    grid, tg = _grids(cfg)
    dyn = dubins_car(1.0, 1.0)
    err = GrowingBoxError(list(cfg.error_rate))
    T_max = max(cfg.horizons)
    cs_times = np.linspace(0.0, T_max, cfg.time_slices)

    with cache.stage(timings, "mpc_table", cfg.progress):
        table, hit = mpc_table(cfg)
    with cache.stage(timings, "nn_training", cfg.progress):
        net, nn_report, nn_hit = nn_policy(cfg, table)

    controllers = {"mpc": table, "nn": net}
    sets, vols, vers, cs_hits = {}, {}, {}, {}
    for name, ctrl in controllers.items():
        t0 = time.perf_counter()
        sets[name], cs_hits[name] = _control_set(cfg, name, ctrl, err, grid, cs_times, dyn, out)
        cache.record(timings, f"control_set_{name}", t0, cfg.progress)
        t0 = time.perf_counter()
        vols[name] = {}
        for T in cfg.horizons:
            # the longest horizon keeps 21 slices: the worst-case error policy needs V at every time to go
            ver = rc.verify(dyn, ctrl, err, grid, failure, T, control_set=sets[name], accuracy=cfg.accuracy,
                            max_principle=cfg.max_principle,
                            progress=cfg.progress, saved_slices=21 if T == T_max else 2, outside=OUTSIDE)
            vols[name][f"{T:.1f}"] = ver.volume(0.0)
            vers[(name, T)] = ver
        cache.record(timings, f"brts_{name}", t0, cfg.progress)

    # Monte Carlo and adversarial falsification on the theta = 0 slice, MPC controller, T max
    t0 = time.perf_counter()
    xs = np.linspace(cfg.lo[0], cfg.hi[0], cfg.mc_states)
    ys = np.linspace(cfg.lo[1], cfg.hi[1], cfg.mc_states)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    states = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], -1)
    import jax

    states = states[np.asarray(jax.vmap(failure)(jnp.asarray(states, jnp.float32))) > 0]
    ver = vers[("mpc", T_max)]
    par = _parallel(cfg, out)
    # the backend in the key: the numba kernel's minima are replays (unit files of the two never mix);
    # "loop-rk4": the continuous loop with replay-confirmed witnesses (older unit files do not apply)
    mkey = cache.key("rover-mc", "loop-rk4", _fingerprint(table), cfg.error_rate, T_max, cfg.mc_samples, cfg.dt, cfg.seed,
                     states, falsify._mc_backend("auto", dyn, table, failure, cfg.dt))
    mc = falsify.in_batches("monte_carlo", dyn, table, err, failure, states, T_max, samples=cfg.mc_samples,
                            dt=cfg.dt, seed=cfg.seed, key=mkey, progress=cfg.progress, **par)
    rep_mc = falsify.soundness_report(ver, mc)
    cache.record(timings, "monte_carlo", t0, cfg.progress)
    # the value function's own worst-case policy, then the adversarial search from its signals
    # (and from zero and random signals): the strongest falsifier we have, for the soundness count
    t0 = time.perf_counter()
    vg = falsify.value_guided(dyn, table, err, failure, states, ver, dt=cfg.dt, keep_errors=True,
                              progress=cfg.progress)
    vgs = {"reported_brt": vg}
    cache.record(timings, "value_guided", t0, cfg.progress)
    exact_brt = None
    if cfg.exact_range_guide:
        # V of the exact range of the table's interpolant over the box (the touched cells reach up
        # to a cell further): a sharper guide for the falsifier, and its BRT shows how much of the
        # reported one is grid-scale padding
        t0 = time.perf_counter()
        cs_exact = rc.control_set(table, err, grid, cs_times, dynamics=dyn, progress=cfg.progress,
                                  table_bound="exact")
        exact_brt = rc.verify(dyn, table, err, grid, failure, T_max, control_set=cs_exact, accuracy=cfg.accuracy,
                              max_principle=cfg.max_principle, progress=cfg.progress, saved_slices=21,
                              outside=OUTSIDE)
        del cs_exact
        cache.record(timings, "exact_range_brt", t0, cfg.progress)
        t0 = time.perf_counter()
        vgs["exact_range_brt"] = falsify.value_guided(dyn, table, err, failure, states, exact_brt, dt=cfg.dt,
                                                      keep_errors=True, progress=cfg.progress)
        vg = falsify.best_of(*vgs.values())
        cache.record(timings, "value_guided_exact_guide", t0, cfg.progress)
    rep_vg = falsify.soundness_report(ver, vg)
    t0 = time.perf_counter()
    akey = cache.key("rover-adversarial", mkey, cfg.adversarial_iterations, cfg.adversarial_starts, vg.errors)
    adv = falsify.in_batches("adversarial", dyn, table, err, failure, states, T_max, dt=cfg.dt, seed=cfg.seed,
                             iterations=cfg.adversarial_iterations, starts=cfg.adversarial_starts,
                             init_errors=vg.errors, key=akey,
                             progress=cfg.progress, **par)
    rep_adv = falsify.soundness_report(ver, adv)
    cache.record(timings, "adversarial", t0, cfg.progress)
    # the BRT states no falsifier reached: does the solver's own model (its control boxes,
    # steered by V) reach failure from them? Where not, V is lower than its model supports.
    # Both readings of the boxes between nodes: interpolated, and the hull of each cell's
    # boxes (what the solve can draw on within one cell)
    t0 = time.perf_counter()
    best = falsify.best_of(mc, vg, adv)

    def attribute(v):
        reach = {b: consistency.inclusion_reach(v, states, dt=cfg.dt, box=b, progress=cfg.progress)
                 for b in ("interpolated", "cell_hull")}
        return consistency.gap_attribution(v, best, reach["interpolated"], cell_hull_min_l=reach["cell_hull"])

    gap = attribute(ver)
    if exact_brt is not None:
        exact_gap = attribute(exact_brt)
    # one path of that model, from the deepest unfalsified state, against what the table can
    # really do at each of its states (the exact-range BRT when there is one: its boxes are the
    # table's range at the nodes, so what lies outside is the grid's resolution alone)
    solver_path = _solver_path(ver if exact_brt is None else exact_brt, "reported" if exact_brt is None else "exact_range",
                               states, best, table, err, cfg.dt)
    cache.record(timings, "solver_model", t0, cfg.progress)
    # worst-case rollouts from the six start states (MPC: table provenance; NN: search in the box)
    from ...rollout import confirm, rollout

    t0 = time.perf_counter()
    ces = {}
    for name, ctrl in controllers.items():
        ces[name] = []
        for x0 in STARTS:
            r = rollout(dyn, ctrl, err, failure, np.asarray(x0), T_max, policy="worst",
                        verification=vers[(name, T_max)], dt=cfg.dt, fast=not cfg.exact_counterexamples)
            # a counterexample is a collision the independent replay confirms (falsify.replay)
            r = confirm(r, dyn, ctrl, err, failure, dt=cfg.dt)
            ces[name].append({"x0": list(x0), "collided": r.collided, "min_l": r.min_l, "policy": r.policy,
                              "confirmed": bool(r.collided and r.confirmed), "replay_min_l": r.replay_min_l,
                              "value_x0": float(vers[(name, T_max)].at(np.asarray(x0))),
                              "x": r.x.tolist(), "x_hat": r.x_hat.tolist()})
    cache.record(timings, "counterexamples", t0, cfg.progress)
    # the NN under perfect estimation: it should reach the goal around the obstacles
    t0 = time.perf_counter()
    nominal = []
    for x0 in STARTS:
        r, end, reached, collided, _ = perfect_estimation_mission(dyn, net, x0, cfg.nominal_duration, cfg)
        nominal.append({"x0": list(x0), "collided": collided, "reached_goal": reached, "x": r.x[:end].tolist()})
    cache.record(timings, "nn_nominal", t0, cfg.progress)
    lights = {}
    if cfg.lights:
        t0 = time.perf_counter()
        for name, ctrl in controllers.items():
            lights[name] = lights_policy(cfg, dyn, ctrl, err, grid, sets[name], out, name)
        cache.record(timings, "lights", t0, cfg.progress)
    keys = ("states", "falsified", "falsified_outside_brt", "falsified_outside_brt_without_margin",
            "brt_not_falsified", "margin", "candidates_not_confirmed", "replay_margin")
    summary = {
        "grid": grid.describe(), "table_grid": tg.describe(), "accuracy": cfg.accuracy,
        "outside": "exit: leaving the domain is not failure (REFERENCE 2.2); the boundary is extrapolated and "
                   "nothing outside the domain is modelled",
        "max_principle": cfg.max_principle, "brt_volume": vols, "nn_mse": nn_report.get("val_mse"), "nn_training": nn_report,
        "mc": {**{k: rep_mc[k] for k in keys}, "samples": cfg.mc_samples, "method": mc.method,
               "snapshots_falsified": {str(k): int(mc.falsified_at(k).sum()) for k in mc.snapshots}},
        "adversarial": {**{k: rep_adv[k] for k in keys}, "iterations": cfg.adversarial_iterations,
                        "starts": "projected gradient from the value-guided signal"
                                  + (f", from zero and from {cfg.adversarial_starts - 1} random signals"
                                     if cfg.adversarial_starts > 1 else " and from zero")},
        "value_guided": {**{k: rep_vg[k] for k in keys},
                         "guides": {g: int(r.falsified.sum()) for g, r in vgs.items()}},
        "gap": gap,
        "exact_range_brt": None if exact_brt is None else {
            **_exact_range_summary(exact_brt, ver, states, best), "gap": exact_gap},
        "solver_path": None if solver_path is None else solver_path[0],
        "counterexamples": {name: int(sum(c["confirmed"] for c in v)) for name, v in ces.items()},
        "nn_nominal": {"reached_goal": int(sum(r["reached_goal"] for r in nominal)),
                       "collisions": int(sum(r["collided"] for r in nominal)), "duration_s": cfg.nominal_duration,
                       "goal_radius_m": cfg.goal_radius},
        "rollouts": ces,
        "lights": {k: {kk: vv for kk, vv in v.items() if kk not in ("runs", "maps")} for k, v in lights.items()},
        "cache": {"mpc_table": "hit" if hit else "computed", "nn": "hit" if nn_hit else "computed",
                  "control_set_nn": "hit" if cs_hits["nn"] else "computed"},
        "answer": {"mpc": sets["mpc"].method, "nn": sets["nn"].method},
        # solves whose values fell far below l's range (verification.check_stable)
        "unstable_solves": [u for (n, T), v in vers.items() for u in _unstable(v, controller=n, horizon=T)]
        + [u for v in lights.values() for u in v.get("unstable_solves", [])],
        "config": asdict(cfg),
    }
    timings["total_s"] = time.perf_counter() - t_all
    summary["timings"] = timings
    if out is not None:
        os.makedirs(out, exist_ok=True)
        from . import report as rep

        t0 = time.perf_counter()
        figs = [_figure_brts(out, grid, vers, cfg), _figure_rollouts(out, ces),
                rep.figure_nn(out, grid, net, sets["nn"], cfg.nn_figure_time, nominal, OBSTACLES, GOAL),
                rep.figure_mc(out, grid, ver, states, mc, adv, cfg.mc_states, OBSTACLES, GOAL, exact_brt)]
        if solver_path is not None:
            figs.append(rep.figure_solver_path(out, *solver_path, OBSTACLES, GOAL))
        if lights:
            figs.append(rep.figure_lights(out, lights, OBSTACLES, GOAL, grid))
        summary["saved"] = rep.write_results(
            out, vers, {"monte_carlo": mc, "value_guided": vg, "adversarial": adv}, best,
            ver.at(states, 0.0, out_of_bounds="nan"), lights, grid,
            {"controller": "mpc", "horizon": T_max, "theta": 0.0, "error_rate": list(cfg.error_rate),
             "samples": cfg.mc_samples, "adversarial_iterations": cfg.adversarial_iterations})
        summary["timings"]["report_s"] = time.perf_counter() - t0
        rep.write_html(out, summary, figs)
        cache.save_json(summary, os.path.join(out, "summary.json"))
        summary["run_dir"] = out
    return summary


def _solver_path(v, brt: str, states, best, table, err, dt):
    """(summary, paths) of the solver's inclusion from the unfalsified BRT state of v with the
    lowest V, both readings of the boxes, checked against the table's exact range (None when
    every BRT state of the slice was falsified)."""
    from . import consistency

    vx = np.asarray(v.at(states, 0.0, out_of_bounds="nan"))
    cand = np.flatnonzero((vx <= 0) & ~best.falsified)
    if not len(cand):
        return None
    i = int(cand[np.argmin(vx[cand])])
    paths = {b: consistency.inclusion_path(v, states[i], controller=table, error=err, dt=dt, box=b)
             for b in ("cell_hull", "interpolated")}
    keys = ("min_l", "steps_to_min", "outside_steps", "max_excess")
    return {"x0": np.asarray(states[i], float).tolist(), "V": float(vx[i]), "falsifiers_min_l": float(best.min_l[i]),
            "brt": brt, **{b: {k: p[k] for k in keys} for b, p in paths.items()}}, paths


def _exact_range_summary(exact_brt, ver, states, best) -> dict:
    """What the exact-range BRT (a diagnostic) says next to the reported one on the slice,
    given the best of the falsifiers per state."""
    from ... import falsify

    rep = falsify.soundness_report(exact_brt, best)
    v_rep = np.asarray(ver.at(states, 0.0, out_of_bounds="nan"))
    v_ex = np.asarray(exact_brt.at(states, 0.0, out_of_bounds="nan"))
    unknown = (v_rep <= 0) & ~best.falsified
    return {
        "volume": exact_brt.volume(0.0), "horizon": exact_brt.horizon,
        "control_set": "exact range of the table's interpolant over the box (not the answer: a diagnostic)",
        "slice_states_in_brt": int((v_ex <= 0).sum()),
        # reported-BRT states that no falsifier reached and the exact-range BRT leaves out
        "unfalsified_outside_it": int((unknown & (v_ex > 0)).sum()),
        "unfalsified": int(unknown.sum()),
        # falsified states the exact-range BRT misses (the reported one must miss none)
        "falsified_outside_it": rep["falsified_outside_brt"],
        "falsified_outside_it_without_margin": rep["falsified_outside_brt_without_margin"],
    }


def _figure_brts(out, grid, vers, cfg):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(11, 5))
    cmap = plt.get_cmap("plasma")
    k0 = int(np.argmin(np.abs(grid.axes[2])))
    for i, T in enumerate(cfg.horizons):
        col = cmap(i / max(len(cfg.horizons) - 1, 1))
        for name, ls in (("nn", "-"), ("mpc", "--")):
            V = np.asarray(vers[(name, T)].value.values[-1])[:, :, k0]
            if np.any(V <= 0) and np.any(V > 0):
                ax.contour(grid.axes[0], grid.axes[1], V.T, levels=[0.0], colors=[col], linestyles=ls)
        ax.plot([], [], color=col, label=f"T = {T:g} s")
    for (cx, cy, r) in OBSTACLES:
        ax.add_patch(plt.Circle((cx, cy), r, color="grey", alpha=0.5))
    ax.plot([], [], "k-", label="NN")
    ax.plot([], [], "k--", label="MPC")
    ax.set_aspect("equal")
    ax.set_xlabel("p_x (m)")
    ax.set_ylabel("p_y (m)")
    ax.set_title("BRT boundaries at theta = 0 (lights off from t = 0)")
    ax.legend(fontsize=7, ncol=2)
    return cache.save_figure(fig, os.path.join(out, "brts.png"))


def _figure_rollouts(out, ces):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(14, 4.5), sharey=True)
    for ax, (name, rs) in zip(axes, ces.items()):
        for (cx, cy, r) in OBSTACLES:
            ax.add_patch(plt.Circle((cx, cy), r, color="grey", alpha=0.5))
        for k, r in enumerate(rs):
            x, xh = np.asarray(r["x"]), np.asarray(r["x_hat"])
            col = plt.get_cmap("tab10")(k)
            ax.plot(x[:, 0], x[:, 1], color=col, label=f"start {k + 1}" + (" (collides)" if r["collided"] else ""))
            ax.plot(xh[:, 0], xh[:, 1], ":", color=col, lw=0.8)
            ax.plot(*r["x0"][:2], "o", color=col)
        ax.set_title(f"{name.upper()}: worst-case errors, true (solid) and perceived (dotted)")
        ax.set_aspect("equal")
        ax.set_xlim(0, 20)
        ax.set_ylim(-5, 5)
        ax.set_xlabel("p_x (m)")
        ax.legend(fontsize=6)
    axes[0].set_ylabel("p_y (m)")
    return cache.save_figure(fig, os.path.join(out, "counterexamples.png"))


def _parallel(cfg: RoverConfig, out):
    """Where the units of this run go (rovercore.parallel)."""
    return {"scheduler": cfg.scheduler, "run_dir": out, "resume": cfg.resume}


def _fingerprint(ctrl):
    """What a controller's results depend on, for cache keys (arrays enter by digest)."""
    if isinstance(ctrl, TabulatedController):
        return np.asarray(ctrl.table)
    return [(np.asarray(W), np.asarray(b)) for W, b in ctrl.weights]


def _unstable(ver, **tag) -> list[dict]:
    """[tag + the solve's stability record] if verify() flagged the solve as blown up, else []."""
    st = ver.description.get("stability", {})
    return [] if st.get("stable", True) else [{**tag, **st}]


def lights_unit(tau, dynamics, controller, error, grid, l_off, control_set, accuracy, max_principle=False) -> dict:
    """One lights-off horizon tau: the BRT of the lights-on BRT with the error growing from 0."""
    import rovercore as rc
    from ...verification import to_arrays

    return to_arrays(rc.verify(dynamics, controller, error, grid, l_off, float(tau), control_set=control_set,
                               accuracy=accuracy, max_principle=max_principle, progress=False, saved_slices=11,
                               outside=OUTSIDE))


def _first(mask):
    """Index of the first True of a 1-D mask, or None."""
    return int(np.argmax(mask)) if np.any(mask) else None


def perfect_estimation_mission(dyn, ctrl, x0, duration: float, cfg: RoverConfig):
    """A zero-error rollout from x0 split at its mission's end, the first state within the
    goal radius (else the whole run): (rollout, end, reached the goal, collided in the
    mission, collided after it)."""
    from ...perception import BoxError
    from ...rollout import rollout

    r = rollout(dyn, ctrl, BoxError([0.0, 0.0, 0.0]), failure, np.asarray(x0), duration, policy="zero", dt=cfg.dt)
    k_goal = goal_step(r.x, GOAL, cfg.goal_radius)
    end = len(r.x) if k_goal is None else k_goal + 1  # states 0 .. end - 1
    hit = contacts(r.l)
    return r, end, k_goal is not None, bool(hit[:end].any()), bool(hit[end:].any())


def contacts(l):
    """l <= 0 elementwise, NaN (off the controller's domain) counting as no contact, as in
    ``Rollout.collided``."""
    l = np.asarray(l)
    return np.where(np.isfinite(l), l <= 0, False)


def goal_step(xs, goal, radius: float):
    """Index of the first state of xs (K, n) within ``radius`` (m) of ``goal`` in (p_x, p_y),
    or None: where a run reaches the goal."""
    xs = np.asarray(xs, float)
    return _first(np.hypot(xs[:, 0] - goal[0], xs[:, 1] - goal[1]) <= radius)


def simulate_lights(dyn, ctrl, rate, taus, vers, starts, duration: float, dt: float, goal=GOAL,
                    goal_radius: float = 0.5) -> dict:
    """The lights policy from every start at once, as one compiled scan (vmapped).

    At each step with no off-period running: d = the largest tau with V_tau(x, 0) > 0; if
    there is one the lights go off for d (error growing as rate * t from 0, the worst case
    of V_tau at time to go d - t, as in ``rollout(policy="worst")``), else they stay on
    for the step (zero error). The switch-on instant at the end of an off-period counts
    one step of lights on. Each step is a piece of the falsifiers' loop (``dynamics.loop_step``:
    the error held, the control re-evaluated at every RK4 stage).

    The mission of a run ends at the first state within ``goal_radius`` (m) of ``goal``, or
    at the first state off the value functions' grid (d(x) is undefined there and the
    lights stay on), else at ``duration``; ``lights_on_fraction`` and the segments count the
    mission only (after the goal the rover drives on, which says nothing about the policy).
    Collisions are judged on the mission too (``collided``); one later, when the rover
    drives on past the goal under a controller with no task left, is reported apart
    (``collided_after_mission``, with the lights' state at that first contact).
    """
    import jax

    from ...dynamics import loop_step, piece_schedule
    from ...rollout import corner_signs, worst_error
    from ...value import node_gradient

    grid = vers[taus[0]].grid
    S = {len(vers[t].value.times) for t in taus}
    if len(S) != 1:
        raise ValueError(f"the lights-off value functions need the same number of saved slices, got {S}")
    n = grid.ndim
    V0 = jnp.asarray(np.stack([np.asarray(vers[t].value.values[-1]) for t in taus]), jnp.float32)
    # not ValueFunction.gradients: cached on every tau's value function, it would hold a second
    # copy (1.5 GB at 100^3 x 11 taus x 11 slices) for the lifetime of the verifications
    grads = jnp.asarray(np.stack([np.stack([node_gradient(grid, v) for v in vers[t].value.values]) for t in taus]),
                        jnp.float32)
    s_times = jnp.asarray(np.stack([np.asarray(vers[t].value.times, float) for t in taus]), jnp.float32)
    tau_arr = jnp.asarray(taus, jnp.float32)
    tau_steps = jnp.asarray([int(round(t / dt)) for t in taus], jnp.int32)
    sched = piece_schedule(duration, dt)
    K = sched.K
    t_k, h_k = jnp.asarray(sched.starts, jnp.float32), jnp.asarray(sched.lengths, jnp.float32)
    u_lo, u_hi = jnp.asarray(dyn.u_lo), jnp.asarray(dyn.u_hi)
    pi = lambda xh: jnp.clip(ctrl.one(xh), u_lo, u_hi)
    signs = corner_signs(n)
    search = not getattr(ctrl, "monotone", False)
    rate = jnp.asarray(rate, jnp.float32)
    n_tau = len(taus)

    # the value functions and gradients are arguments, not closure constants: captured, XLA
    # embeds them (1.3 GB on 100^3 x 10 taus x 11 slices) in the compiled program
    def one(x0, V0, grads, s_times):
        def step(carry, k):
            x, rem, ti, el = carry
            vals = jax.vmap(lambda V: grid.interpolate(V, x, out_of_bounds="nan"))(V0)
            ok = jnp.where(jnp.isfinite(vals), vals > 0, False)
            best = jnp.where(ok.any(), n_tau - 1 - jnp.argmax(ok[::-1]), -1)
            start = (rem == 0) & (best >= 0)
            rem = jnp.where(start, tau_steps[jnp.maximum(best, 0)], rem)
            ti = jnp.where(start, best, ti)
            el = jnp.where(start, 0, el)
            off = rem > 0
            t_el = el.astype(jnp.float32) * dt
            s = t_el - tau_arr[ti]
            st = s_times[ti]
            k = jnp.argmin(jnp.where(st >= s - 1e-6, st - s, jnp.inf))
            p = grid.interpolate(grads[ti, k], x, out_of_bounds="nan")
            p = jnp.where(jnp.isfinite(p), p, 0.0)
            e = jnp.where(off, worst_error(dyn, pi, p, x, rate * t_el, signs, search, t_k[k]), 0.0)
            # e held over the piece, the control re-evaluated at every stage: the loop of the
            # falsifiers and rollouts (dynamics.loop_step)
            x_new = loop_step(dyn, pi, x, t_k[k], h_k[k], e)
            rem_new = jnp.where(off, rem - 1, 0)
            return (x_new, rem_new, ti, el + 1), (x_new, x + e, off, off & (rem_new == 0), failure(x_new), ti)

        init = (x0, jnp.int32(0), jnp.int32(0), jnp.int32(0))
        return jax.lax.scan(step, init, jnp.arange(K))[1]

    xs, xh, off, switch, ls, ti = (np.asarray(a) for a in jax.jit(jax.vmap(one, in_axes=(0, None, None, None)))(
        jnp.asarray(starts, jnp.float32), V0, grads, s_times))
    runs = []
    glo, ghi = np.asarray(grid.lo), np.asarray(grid.hi)
    per = np.array([grid.is_periodic(i) for i in range(n)])
    for b, x0 in enumerate(starts):
        X = np.concatenate([np.asarray(x0, np.float32)[None], xs[b]], 0)
        off_grid = ~np.all(np.isfinite(X[:K]) & (per | ((X[:K] >= glo) & (X[:K] <= ghi))), 1)
        ends = [(k, why) for k, why in ((goal_step(X[:K], goal, goal_radius), "goal"),
                                        (_first(off_grid), "left_grid"))
                if k is not None]
        end, why = min(ends) if ends else (K, "duration")  # steps 0 .. end - 1 are the mission
        on_pts = np.concatenate([X[:end][~off[b, :end]], xs[b][:end][switch[b, :end]]], 0)
        segs, k = [], 0
        while k < end:  # run-length segments of the lights state
            j = k
            while j < end and off[b, j] == off[b, k] and (not off[b, k] or ti[b, j] == ti[b, k]) and not (
                    j > k and off[b, k] and switch[b, j - 1]):
                j += 1
            segs.append({"t0": k * dt, "duration": (j - k) * dt, "lights": "off" if off[b, k] else "on",
                         **({"tau": float(taus[ti[b, k]])} if off[b, k] else {}),
                         "min_l": float(np.nanmin(ls[b, k:j])) if np.isfinite(ls[b, k:j]).any() else None})
            k = j
        on_steps = int((~off[b, :end]).sum()) + int(switch[b, :end].sum())
        # ls[b, k] is l at X[k + 1]: the mission's states X[1 .. end]
        hit = contacts(ls[b])
        late = np.flatnonzero(hit[end:])
        runs.append({"x0": list(x0), "collided": bool(hit[:end].any()),
                     "collided_after_mission": bool(late.size),
                     "lights_at_collision_after_mission": (None if not late.size else
                                                           "off" if off[b, end + late[0]] else "on"),
                     "left_domain": bool(not np.all(np.isfinite(X))), "segments": segs, "x": X.tolist(),
                     "x_hat": xh[b].tolist(), "lights_on_points": on_pts.tolist(),
                     "end": why, "end_step": end, "mission_time_s": end * dt, "lights_on_steps": on_steps,
                     "lights_on_fraction": on_steps / max(end, 1)})
    return {"runs": runs}


def lights_policy(cfg: RoverConfig, dyn, ctrl, err, grid, cs, out=None, name="ctrl") -> dict:
    """The longest safe lights-off duration d(x) and its closed-loop test.

    The lights-on BRT (zero error, 5 s) is the failure set; for every tau on the tau grid
    one BRT with the error growing from 0 (lights switched off at t = 0) over horizon tau
    gives V_tau; d(x) = the largest tau with V_tau(x) > 0 (0 if none): exact on the tau
    grid, one solve per tau (not the reference's single conservative solve). Policy: when
    the lights go off at x, keep them off for d(x), then switch them on (the error
    resets) and repeat; with d(x) = 0 they stay on for one step. Simulated for
    ``lights_duration`` s from the six start states with worst-case errors.
    """
    import rovercore as rc
    from ...perception import BoxError

    T_on = max(cfg.horizons)
    on = rc.verify(dyn, ctrl, BoxError([0.0, 0.0, 0.0]), grid, failure, T_on, accuracy=cfg.accuracy,
                   max_principle=cfg.max_principle,
                   progress=False, saved_slices=2, outside=OUTSIDE)
    # the lights-on BRT is the new failure set, inflated by the grid's numerical error (one
    # cell diagonal x |grad V|, the margin of the soundness reports): err towards "unsafe"
    from ...value import node_gradient

    v_on = np.asarray(on.value.values[-1])
    margin = float(np.linalg.norm(grid.spacing)) * np.linalg.norm(node_gradient(grid, v_on), axis=-1)
    l_off = v_on - margin
    from ... import parallel
    from ...verification import from_arrays

    units = [parallel.Unit(f"lights-{name}-tau{tau:g}", {"tau": float(tau)}) for tau in cfg.lights_taus]
    key = cache.key("rover-lights", name, _fingerprint(ctrl), cfg.error_rate, cfg.grid, cfg.accuracy, cfg.time_slices,
                    T_on, cfg.max_principle)
    res = parallel.run_units(lights_unit, units, out, key=key, shared={
        "dynamics": dyn, "controller": ctrl, "error": err, "grid": grid, "l_off": l_off, "control_set": cs,
        "accuracy": cfg.accuracy, "max_principle": cfg.max_principle}, scheduler=cfg.scheduler, resume=cfg.resume, progress=cfg.progress,
        desc=f"lights-off BRTs ({name})",
        # XLA already runs one solve on every core: "auto" keeps the horizons in this process (on
        # 2 cores a local cluster took 88 s for the MPC's, against 62 s here: one compile, no
        # shipping of the control set); an address or "local" still spreads them
        min_cluster_units=1 << 30)
    res.raise_failed()
    vers = {tau: from_arrays(res.results[u.name]) for tau, u in zip(cfg.lights_taus, units)}
    taus = sorted(cfg.lights_taus)
    d_map = np.zeros(grid.shape, np.float32)
    for tau in taus:  # ascending: the largest tau whose BRT leaves x out wins
        d_map = np.where(np.asarray(vers[tau].value.values[-1]) > 0, np.float32(tau), d_map)
    sim = simulate_lights(dyn, ctrl, np.asarray(cfg.error_rate, np.float32), taus, vers, STARTS,
                          cfg.lights_duration, cfg.dt, GOAL, cfg.goal_radius)
    runs = sim["runs"]
    collisions = sum(r["collided"] for r in runs)
    mission_steps = sum(r["end_step"] for r in runs)
    always_on, always_on_late = [], []
    for x0 in STARTS:  # the same mission rule: start to goal, later contacts apart
        *_, collided, late = perfect_estimation_mission(dyn, ctrl, x0, cfg.lights_duration, cfg)
        always_on.append(collided)
        always_on_late.append(late)
    unstable = [u for tau, v in vers.items() for u in _unstable(v, controller=name, lights_off_tau=tau)]
    unstable += _unstable(on, controller=name, lights_on=True)
    ends = [r["end"] for r in runs]
    return {"unstable_solves": unstable, "collisions": collisions,
            # after the goal (the rover drives on; not the policy's task): reported, not hidden
            "collisions_after_mission": int(sum(r["collided_after_mission"] for r in runs)),
            # over the six missions' time together (start to goal, or to the grid's edge)
            "lights_on_fraction": sum(r["lights_on_steps"] for r in runs) / max(mission_steps, 1),
            "mission_time_s": mission_steps * cfg.dt,
            "missions_ended": {w: ends.count(w) for w in ("goal", "left_grid", "duration") if w in ends},
            "runs": runs,
            "collided": [bool(r["collided"]) for r in runs], "always_on_collided": always_on,
            "always_on_collisions": int(sum(always_on)),
            "always_on_collisions_after_mission": int(sum(always_on_late)), "always_on_fraction": 1.0, "taus": taus,
            # grid arrays for the run directory (not the JSON summary)
            "maps": {"lights_off_duration": d_map, "lights_on_value": v_on},
            "rule": "d(x) = largest tau with V_tau(x) > 0, one BRT per tau (exact on the tau grid); failure set of "
                    "the lights-off BRTs: the lights-on BRT inflated by one cell diagonal x |grad V|"}
