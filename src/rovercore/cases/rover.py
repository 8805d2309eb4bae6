"""Rover navigation in the dark (paper section 6.2, REFERENCE 2.2) -- first part.

Dubins rover (v = 1 m/s, |w| <= 1 rad/s) on [0, 20] x [-5, 5] x [-pi, pi) (theta
periodic), seven circular obstacles (l = min distance minus radius), horizon 5 s,
perception error with the lights off growing as (0.1, 0.1, 0.02) t.

This module computes: the MPC expert's table (batched JAX solver, deterministic, on
the grid extended by the largest error), the imitation NN (2 x 128 ReLU on
(p_x, p_y, sin theta, cos theta)), both control sets on the state-time grid, the BRTs
for T = 1..5 s with their volumes, a Monte Carlo baseline and the adversarial
falsifier on the theta = 0 slice with soundness counts. Expensive artefacts are cached
by a hash of everything they depend on. Not yet here (see the issue): the
counterexample figures from the six start states and the lights policy.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass, replace

import jax.numpy as jnp
import numpy as np

from . import cache
from ..controllers import MLPController, TabulatedController
from ..controllers.mpc import RoverMPC
from ..errors import GrowingBoxError
from ..grid import Grid
from ..systems import dubins_car

__all__ = ["RoverConfig", "run", "quick"]

OBSTACLES = ((3.0, 2.0, 1.0), (6.0, -1.0, 0.3), (9.0, 0.8, 0.5), (12.0, -1.5, 0.7), (14.0, 1.0, 0.4),
             (17.0, -0.5, 0.6), (18.5, 1.5, 0.4))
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
    nn_hidden: tuple[int, int] = (128, 128)
    nn_epochs: int = 60
    mc_states: int = 100  # per axis on the theta = 0 slice
    mc_samples: int = 10_000
    adversarial_iterations: int = 60
    dt: float = 0.01
    lights: bool = True
    lights_taus: tuple[float, ...] = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5, 5.0)
    lights_duration: float = 20.0
    cache_dir: str | None = "runs/cache"
    seed: int = 0
    # where the units run (rovercore.parallel): "auto", "inprocess", "local" or an address
    scheduler: str = "auto"
    resume: bool = False  # reuse the finished units in the run directory
    progress: bool = True


def quick(config: RoverConfig = RoverConfig()) -> RoverConfig:
    return replace(config, grid=(41, 41, 32), time_slices=26, nn_hidden=(64, 64), nn_epochs=15, mc_states=12,
                   mc_samples=100, adversarial_iterations=25, dt=0.02, lights_taus=(1.0, 2.0, 3.0, 4.0, 5.0),
                   lights_duration=10.0)


def failure(x):
    obs = jnp.asarray(OBSTACLES, jnp.float32)
    return jnp.min(jnp.hypot(x[0] - obs[:, 0], x[1] - obs[:, 1]) - obs[:, 2])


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


def nn_policy(cfg: RoverConfig, table: TabulatedController):
    from ..controllers.training import fit_mlp

    key = _key("nn", cfg.nn_hidden, cfg.nn_epochs, cfg.seed, hashlib.sha256(np.asarray(table.table).tobytes()).hexdigest())
    report = {}

    def compute():
        X = table.grid.states(np.float32).reshape(-1, 3)
        net, rep = fit_mlp(X, np.asarray(table.table).reshape(-1), hidden=cfg.nn_hidden, periodic_inputs=(2,),
                           epochs=cfg.nn_epochs, batch_size=1024, seed=cfg.seed, u_lo=[-1.0], u_hi=[1.0],
                           progress=cfg.progress, name="NN imitation of the MPC")
        report.update(rep.to_dict())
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
    from .. import falsify

    t_all = time.perf_counter()
    timings = {}
    grid, tg = _grids(cfg)
    dyn = dubins_car(1.0, 1.0)
    err = GrowingBoxError(list(cfg.error_rate))
    T_max = max(cfg.horizons)
    cs_times = np.linspace(0.0, T_max, cfg.time_slices)

    t0 = time.perf_counter()
    table, hit = mpc_table(cfg)
    timings["mpc_table_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    net, nn_report, nn_hit = nn_policy(cfg, table)
    timings["nn_training_s"] = time.perf_counter() - t0

    controllers = {"mpc": table, "nn": net}
    sets, vols, vers = {}, {}, {}
    for name, ctrl in controllers.items():
        t0 = time.perf_counter()
        sets[name] = rc.control_set(ctrl, err, grid, cs_times, dynamics=dyn, progress=cfg.progress,
                                    parallel=_parallel(cfg, out))
        timings[f"control_set_{name}_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        vols[name] = {}
        for T in cfg.horizons:
            # the longest horizon keeps 21 slices: the worst-case error policy needs V at every time to go
            ver = rc.verify(dyn, ctrl, err, grid, failure, T, control_set=sets[name], accuracy=cfg.accuracy,
                            progress=cfg.progress, saved_slices=21 if T == T_max else 2)
            vols[name][f"{T:.1f}"] = ver.volume(0.0)
            vers[(name, T)] = ver
        timings[f"brts_{name}_s"] = time.perf_counter() - t0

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
    mkey = cache.key("rover-mc", _digest(table), cfg.error_rate, T_max, cfg.mc_samples, cfg.dt, cfg.seed,
                     hashlib.sha256(states.tobytes()).hexdigest()[:16])
    mc = falsify.in_batches("monte_carlo", dyn, table, err, failure, states, T_max, samples=cfg.mc_samples,
                            dt=cfg.dt, seed=cfg.seed, key=mkey, progress=cfg.progress, **par)
    rep_mc = falsify.soundness_report(ver, mc)
    timings["monte_carlo_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    akey = cache.key("rover-adversarial", mkey, cfg.adversarial_iterations)
    adv = falsify.in_batches("adversarial", dyn, table, err, failure, states, T_max, dt=cfg.dt, seed=cfg.seed,
                             iterations=cfg.adversarial_iterations, key=akey, progress=cfg.progress, **par)
    rep_adv = falsify.soundness_report(ver, adv)
    timings["adversarial_s"] = time.perf_counter() - t0
    # worst-case rollouts from the six start states (MPC: table provenance; NN: search in the box)
    from ..rollout import rollout

    t0 = time.perf_counter()
    ces = {}
    for name, ctrl in controllers.items():
        ces[name] = []
        for x0 in STARTS:
            r = rollout(dyn, ctrl, err, failure, np.asarray(x0), T_max, policy="worst",
                        verification=vers[(name, T_max)], dt=cfg.dt)
            ces[name].append({"x0": list(x0), "collided": r.collided, "min_l": r.min_l, "policy": r.policy,
                              "value_x0": float(vers[(name, T_max)].at(np.asarray(x0))),
                              "x": r.x.tolist(), "x_hat": r.x_hat.tolist()})
    timings["counterexamples_s"] = time.perf_counter() - t0
    lights = {}
    if cfg.lights:
        t0 = time.perf_counter()
        for name, ctrl in controllers.items():
            lights[name] = lights_policy(cfg, dyn, ctrl, err, grid, sets[name], out, name)
        timings["lights_s"] = time.perf_counter() - t0
    keys = ("states", "falsified", "falsified_outside_brt", "falsified_outside_brt_without_margin",
            "brt_not_falsified", "margin")
    summary = {
        "grid": grid.describe(), "table_grid": tg.describe(), "accuracy": cfg.accuracy,
        "brt_volume": vols, "nn_mse": nn_report.get("val_mse"), "nn_training": nn_report,
        "mc": {**{k: rep_mc[k] for k in keys}, "samples": cfg.mc_samples,
               "snapshots_falsified": {str(k): int((v <= 0).sum()) for k, v in mc.snapshots.items()}},
        "adversarial": {**{k: rep_adv[k] for k in keys}, "iterations": cfg.adversarial_iterations},
        "counterexamples": {name: int(sum(c["collided"] for c in v)) for name, v in ces.items()},
        "rollouts": ces,
        "lights": {k: {kk: vv for kk, vv in v.items() if kk != "runs"} for k, v in lights.items()},
        "cache": {"mpc_table": "hit" if hit else "computed", "nn": "hit" if nn_hit else "computed"},
        "answer": {"mpc": sets["mpc"].method, "nn": sets["nn"].method},
        "not_yet": ["NN bound/nominal figure and NN rollouts under perfect estimation", "HTML report",
                    "lights-policy figure"],
        "config": asdict(cfg),
    }
    timings["total_s"] = time.perf_counter() - t_all
    summary["timings"] = timings
    if out is not None:
        os.makedirs(out, exist_ok=True)
        _figure_brts(out, grid, vers, cfg)
        _figure_rollouts(out, ces)
        cache.save_json(summary, os.path.join(out, "summary.json"))
        summary["run_dir"] = out
    return summary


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
    cache.save_figure(fig, os.path.join(out, "brts.png"))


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
    cache.save_figure(fig, os.path.join(out, "counterexamples.png"))


def _parallel(cfg: RoverConfig, out):
    """Where the units of this run go (rovercore.parallel)."""
    return {"scheduler": cfg.scheduler, "run_dir": out, "resume": cfg.resume}


def _digest(ctrl) -> str:
    if isinstance(ctrl, TabulatedController):
        return hashlib.sha256(np.asarray(ctrl.table).tobytes()).hexdigest()[:16]
    return hashlib.sha256(b"".join(np.asarray(W).tobytes() + np.asarray(b).tobytes()
                                   for W, b in ctrl.weights)).hexdigest()[:16]


def lights_unit(tau, dynamics, controller, error, grid, l_off, control_set, accuracy) -> dict:
    """One lights-off horizon tau: the BRT of the lights-on BRT with the error growing from 0."""
    import rovercore as rc
    from ..verification import to_arrays

    return to_arrays(rc.verify(dynamics, controller, error, grid, l_off, float(tau), control_set=control_set,
                               accuracy=accuracy, progress=False, saved_slices=11))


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
    from ..errors import BoxError
    from ..rollout import rollout

    T_on = max(cfg.horizons)
    on = rc.verify(dyn, ctrl, BoxError([0.0, 0.0, 0.0]), grid, failure, T_on, accuracy=cfg.accuracy,
                   progress=False, saved_slices=2)
    l_off = np.asarray(on.value.values[-1])  # lights-on value: its BRT is the new failure set
    from .. import parallel
    from ..verification import from_arrays

    units = [parallel.Unit(f"lights-{name}-tau{tau:g}", {"tau": float(tau)}) for tau in cfg.lights_taus]
    key = cache.key("rover-lights", name, _digest(ctrl), cfg.error_rate, cfg.grid, cfg.accuracy, cfg.time_slices,
                    T_on)
    res = parallel.run_units(lights_unit, units, out, key=key, shared={
        "dynamics": dyn, "controller": ctrl, "error": err, "grid": grid, "l_off": l_off, "control_set": cs,
        "accuracy": cfg.accuracy}, scheduler=cfg.scheduler, resume=cfg.resume, progress=cfg.progress,
        desc=f"lights-off BRTs ({name})")
    res.raise_failed()
    vers = {tau: from_arrays(res.results[u.name]) for tau, u in zip(cfg.lights_taus, units)}
    taus = sorted(cfg.lights_taus)

    def d_of(x):
        d = 0.0
        for tau in taus:
            if float(vers[tau].at(x, out_of_bounds="nan")) > 0:
                d = tau
        return d

    runs, collisions, on_time = [], 0, 0.0
    step_on = cfg.dt
    for x0 in STARTS:
        x = np.asarray(x0, float)
        t, segs, hit, lights_on = 0.0, [], False, 0.0
        while t < cfg.lights_duration - 1e-9 and not hit:
            d_full = d_of(x)
            if d_full < step_on:  # no safe off-time: keep the lights on for a step (zero error)
                dur = min(step_on, cfg.lights_duration - t)
                r = rollout(dyn, ctrl, BoxError([0.0, 0.0, 0.0]), failure, x, dur, policy="zero", dt=cfg.dt)
                lights_on += dur
                state = "on"
            else:
                dur = min(d_full, cfg.lights_duration - t)
                if dur < cfg.dt:
                    break
                r = rollout(dyn, ctrl, err, failure, x, dur, policy="worst", verification=vers[d_full], dt=cfg.dt,
                            fast=True)
                lights_on += cfg.dt  # the switch-on instant that resets the error
                state = "off"
            hit = hit or r.collided
            segs.append({"t0": t, "duration": dur, "lights": state})
            x = r.x[-1]
            t += dur
        collisions += int(hit)
        on_time += lights_on / max(t, 1e-9)
        runs.append({"x0": list(x0), "collided": hit, "segments": segs})
    always_on = sum(rollout(dyn, ctrl, BoxError([0.0, 0.0, 0.0]), failure, np.asarray(x0), cfg.lights_duration,
                            policy="zero", dt=cfg.dt).collided for x0 in STARTS)
    return {"collisions": collisions, "lights_on_fraction": on_time / len(STARTS), "runs": runs,
            "always_on_collisions": int(always_on), "always_on_fraction": 1.0, "taus": taus,
            "rule": "d(x) = largest tau with V_tau(x) > 0, one BRT per tau (exact on the tau grid)"}
