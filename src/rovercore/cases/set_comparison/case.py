"""HJ verification against set-based NN-control-system verification (paper appendix,
REFERENCE 2.3).

Dubins car (v = 1 m/s, |w| <= 1 rad/s), one obstacle (16, 0) of radius 1, goal (20, 0),
fixed perception error (0.5 m, 0.5 m, 0.1 rad), grid 100^3 over [0, 20] x [-5, 5] x
[-pi, pi) (theta periodic), a pure ReLU MLP 3-128-128-1 on the raw state imitating the
single-obstacle MPC (margin 0.5) on 500,000 random states. BRT volumes for
T = 0.5 ... 2.5 s and 5 s by:

1. ``rovercore``: per-cell CROWN control set + window, intersected with the box bound
   (both are sound; on coarse grids a window of whole cells reaches past the error box
   and the box bound is the tighter one), HJ BRT (conservative);
2. ``box_crown``: one CROWN call per whole error box (the paper's pipeline), HJ BRT;
   ``box_crown_ibp``: one CROWN-IBP call per box (IBP intermediates, CROWN output: what
   the authors' code ran); ``box_ibp``: one IBP call per box;
3. ``immrax``: the set-based peer (``rovercore.setbased``): interval / mixed-monotone
   embedding reachability of the time-reversed closed loop from the obstacle, boxes
   rasterised outward;
4. ``falsified``: the value-guided worst-case falsifier on the candidate nodes (the
   rovercore BRT and one node around it): nodes proven unsafe, a lower bound on the
   true BRT.

One HJ solve per method covers all horizons: the problem is time-invariant, so the
BRT for horizon T is {V(x, time to go T) <= 0} of the longest solve.

Leaving the grid: the comparison's problem is the rover's Dubins car with one obstacle
(REFERENCE 2.3 "Same Dubins car"; 2.2: "Leaving the domain is not failure"), and its
peers compute the set that reaches the obstacle (NNV and immrax propagate the obstacle
backward; leaving the domain is no failure to them either). So the HJ solves use
verify(outside="exit"): the boundary is extrapolated and nothing outside the domain is
modelled. Counting the exit as failure would add every state that can leave within T
to the BRT and compare a different set with the published volumes.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass, replace

import jax.numpy as jnp
import numpy as np

from .. import cache

__all__ = ["SetComparisonConfig", "run", "quick", "PUBLISHED", "METHODS"]

# REFERENCE 2.3 / the paper's appendix table: T -> (paper's HJ result, NNV 2.0), m^2 rad
PUBLISHED = {0.5: (27.4, 50.9), 1.0: (39.9, 94.9), 1.5: (58.1, 162.2), 2.0: (82.8, 260.9), 2.5: (115.3, 365.3)}
METHODS = ("falsified", "rovercore", "box_crown", "box_crown_ibp", "box_ibp", "immrax")


@dataclass(frozen=True)
class SetComparisonConfig:
    grid: tuple[int, int, int] = (100, 100, 100)
    lo: tuple[float, float, float] = (0.0, -5.0, -np.pi)
    hi: tuple[float, float, float] = (20.0, 5.0, np.pi)
    obstacle: tuple[float, float, float] = (16.0, 0.0, 1.0)  # centre x, y (m), radius (m)
    goal: tuple[float, float] = (20.0, 0.0)
    error: tuple[float, float, float] = (0.5, 0.5, 0.1)  # m, m, rad
    horizons: tuple[float, ...] = (0.5, 1.0, 1.5, 2.0, 2.5, 5.0)
    accuracy: str = "very_high"
    n_train: int = 500_000
    mpc_margin: float = 0.5
    nn_hidden: tuple[int, int] = (128, 128)
    nn_epochs: int = 30
    immrax_xy: int = 4  # the obstacle's bounding square split immrax_xy x immrax_xy
    immrax_theta: int = 100  # heading slices (the paper's NNV set-up)
    immrax_dt: float = 0.01
    falsify_dt: float = 0.02
    falsify_search: bool = False  # gradient search inside the box on top of the corners
    cache_dir: str | None = "runs/cache"
    seed: int = 0
    progress: bool = True

    def validate(self):
        if not self.horizons or min(self.horizons) <= 0:
            raise ValueError(f"horizons must be positive, got {self.horizons}")
        if min(self.error) < 0 or not np.all(np.isfinite(self.error)):
            raise ValueError(f"the error bound must be finite and >= 0, got {self.error}")
        if self.n_train < 100:
            raise ValueError(f"n_train must be at least 100, got {self.n_train}")


def quick(config: SetComparisonConfig = SetComparisonConfig()) -> SetComparisonConfig:
    return replace(config, grid=(51, 51, 40), horizons=(0.5, 1.0, 1.5, 2.0, 2.5), n_train=30_000, nn_epochs=25,
                   immrax_xy=2, immrax_theta=40, immrax_dt=0.02, accuracy="high")


def _failure(cfg):
    cx, cy, r = (float(v) for v in cfg.obstacle)

    def l(x):
        return jnp.hypot(x[0] - cx, x[1] - cy) - r

    return l


def training_data(cfg: SetComparisonConfig):
    """n_train uniform random states and the single-obstacle MPC's first control (cached)."""
    from ..rover.mpc import RoverMPC

    mpc = RoverMPC(obstacles=(tuple(cfg.obstacle),), goal=tuple(cfg.goal), margin=cfg.mpc_margin)
    k = cache.key("set-comparison-data", asdict(mpc), cfg.n_train, cfg.seed, cfg.lo, cfg.hi)

    def compute():
        rng = np.random.default_rng(cfg.seed)
        X = rng.uniform(cfg.lo, cfg.hi, (cfg.n_train, 3)).astype(np.float32)
        Y, _ = mpc.table(X, progress=cfg.progress)
        return {"X": X, "Y": np.asarray(Y, np.float32).reshape(-1)}

    return cache.cached(cfg.cache_dir, "setcmp-data", k, compute, cache.save_npz,
                        lambda p: dict(np.load(p, allow_pickle=False)))


def network(cfg: SetComparisonConfig, data):
    """The pure ReLU 3-128-128-1 imitation net on the raw state (cached), and its training report."""
    import json

    from ...controllers import MLPController
    from ...controllers.training import fit_mlp

    k = cache.key("set-comparison-nn", cfg.nn_hidden, cfg.nn_epochs, cfg.seed, np.asarray(data["X"]),
                  np.asarray(data["Y"]))
    path = None if cfg.cache_dir is None else os.path.join(cfg.cache_dir, f"setcmp-nn-{k}")
    if path and os.path.exists(path + ".npz"):
        return MLPController.load(path + ".npz"), json.load(open(path + ".json")), True
    net, rep = fit_mlp(data["X"], data["Y"], hidden=cfg.nn_hidden, epochs=cfg.nn_epochs, batch_size=1024,
                       learning_rate=2e-3, patience=10, seed=cfg.seed, u_lo=[-1.0], u_hi=[1.0],
                       progress=cfg.progress, name="ReLU imitation of the single-obstacle MPC")
    report = rep.to_dict()
    if path:
        os.makedirs(cfg.cache_dir, exist_ok=True)
        net.save(path + ".npz")
        cache.save_json(report, path + ".json")
    return net, report, False


def immrax_masks(cfg, grid, dyn, net, horizons):
    """Rasterised set-based BRTs, one bool mask per horizon, and the partition used."""
    from . import setbased

    lo0, hi0 = setbased.obstacle_partition(cfg.obstacle[:2], cfg.obstacle[2], cfg.immrax_xy, cfg.immrax_theta,
                                           cfg.lo[2], cfg.hi[2])
    T_max = max(horizons)
    blo, bhi = setbased.reach_boxes(dyn, net, cfg.error, lo0, hi0, T_max, cfg.immrax_dt, progress=cfg.progress)
    # the hull of consecutive boxes covers the motion between the Euler steps
    hlo = np.minimum(blo[:, :-1], blo[:, 1:])
    hhi = np.maximum(bhi[:, :-1], bhi[:, 1:])
    masks = {}
    for T in horizons:
        K = int(round(T / cfg.immrax_dt))
        masks[T] = setbased.rasterise(grid, hlo[:, :K], hhi[:, :K]) | setbased.rasterise(grid, lo0, hi0)
    info = {"initial_boxes": int(len(lo0)), "partition": f"bounding square of the obstacle split "
            f"{cfg.immrax_xy}x{cfg.immrax_xy} (boxes meeting the disc) x {cfg.immrax_theta} theta slices",
            "dt": cfg.immrax_dt, "integrator": "explicit Euler on immrax's embedding system",
            "inclusions": "immrax.natif (plant), immrax.crown (network over the perceived box), clamp to [-1, 1]",
            "rasterisation": "nodes whose cells meet the hull of consecutive boxes",
            "final_width_mean": np.mean(bhi[:, -1] - blo[:, -1], 0).tolist()}
    return masks, info, (blo, bhi)


def run(cfg: SetComparisonConfig = SetComparisonConfig(), out: str | None = None) -> dict:
    import rovercore as rc
    from ... import falsify
    from ...perception import BoxError
    from ...grid import Grid
    from ...systems import dubins_car

    cfg.validate()
    t_all = time.perf_counter()
    timings = {}
    grid = Grid(cfg.lo, cfg.hi, cfg.grid, periodic_dims=2)
    dyn = dubins_car(1.0, 1.0)
    err = BoxError(list(cfg.error))
    l = _failure(cfg)
    horizons = tuple(sorted(float(T) for T in cfg.horizons))
    T_max = horizons[-1]

    with cache.stage(timings, "mpc_labels"):
        data, data_hit = training_data(cfg)
    with cache.stage(timings, "nn_training"):
        net, nn_report, nn_hit = network(cfg, data)

    pipelines = {"rovercore": ("cells+box", "crown"), "box_crown": ("box", "crown"),
                 "box_crown_ibp": ("box", "crown_ibp"), "box_ibp": ("box", "ibp")}
    masks, vers, answers = {}, {}, {}
    fwd = [T_max - T for T in horizons]
    for name, (how, bound) in pipelines.items():
        t0 = time.perf_counter()
        cs = rc.control_set(net, err, grid, dynamics=dyn, nn_method=how, nn_bound=bound, progress=cfg.progress)
        timings[f"control_set_{name}_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        ver = rc.verify(dyn, net, err, grid, l, T_max, times=fwd, control_set=cs, accuracy=cfg.accuracy,
                        saved_slices=int(round(T_max / 0.25)) + 1 if name == "rovercore" else 2,
                        progress=cfg.progress, outside="exit")
        timings[f"hj_{name}_s"] = time.perf_counter() - t0
        masks[name] = {T: np.asarray(ver.brt(T_max - T)) for T in horizons}
        vers[name] = ver
        answers[name] = ver.description["answer"] + f"; control set: {cs.method}"

    t0 = time.perf_counter()
    masks["immrax"], immrax_info, _ = immrax_masks(cfg, grid, dyn, net, horizons)
    timings["immrax_s"] = time.perf_counter() - t0

    # falsifier: candidates are the rovercore BRT and one node around it (to test soundness);
    # a node falsified for T is falsified for every longer horizon
    t0 = time.perf_counter()
    from scipy.ndimage import binary_dilation

    states = grid.states(np.float32)
    fals = np.zeros(grid.shape, bool)
    fals_masks, outside = {}, {}
    tried = 0
    for T in horizons:
        cand = binary_dilation(masks["rovercore"][T], iterations=1) & ~fals
        ids = np.flatnonzero(cand)
        tried += len(ids)
        if len(ids):
            res = falsify.value_guided(dyn, net, err, l, states.reshape(-1, 3)[ids], vers["rovercore"], T,
                                       dt=cfg.falsify_dt, search=cfg.falsify_search, progress=cfg.progress)
            hit = np.zeros(grid.size, bool)
            hit[ids[res.falsified]] = True
            fals |= hit.reshape(grid.shape)
        fals_masks[T] = fals.copy()
        # soundness up to the grid's numerical error: falsified nodes whose V exceeds one
        # cell diagonal x |grad V| (falsify.soundness_report) must not exist
        ids_f = np.flatnonzero(fals)
        pts = states.reshape(-1, 3)[ids_f]
        # these nodes were falsified and replay-confirmed above (res.falsified)
        rep = falsify.soundness_report(vers["rovercore"], falsify.Falsification(
            pts, np.full(len(ids_f), -1.0, np.float32), np.empty((0,), np.float32), "value-guided", {},
            cfg.falsify_dt, confirmed=np.ones(len(ids_f), bool)), t=T_max - T)
        outside[T] = {"beyond_margin": rep["falsified_outside_brt"],
                      "without_margin": int((fals & ~masks["rovercore"][T]).sum()), "margin": rep["margin"]}
    masks["falsified"] = fals_masks
    timings["falsifier_s"] = time.perf_counter() - t0

    cv = grid.cell_volume
    volume = {m: [float(masks[m][T].sum() * cv) for T in horizons] for m in METHODS}
    ratio = {m: [v / r if r > 0 else float("nan") for v, r in zip(volume[m], volume["rovercore"])] for m in METHODS}
    ordering = {f"{T:g}": {
        "falsified<=rovercore": volume["falsified"][i] <= volume["rovercore"][i] + 1e-12,
        "rovercore<=box_crown": volume["rovercore"][i] <= volume["box_crown"][i] + 1e-12,
        "box_crown<=box_crown_ibp": volume["box_crown"][i] <= volume["box_crown_ibp"][i] + 1e-12,
        "box_crown_ibp<=box_ibp": volume["box_crown_ibp"][i] <= volume["box_ibp"][i] + 1e-12,
        "rovercore<=immrax": volume["rovercore"][i] <= volume["immrax"][i] + 1e-12,
    } for i, T in enumerate(horizons)}
    summary = {
        "T": list(horizons),
        "volume": volume,
        "ratio_to_rovercore": ratio,
        "ordering": ordering,
        "falsified_outside_rovercore": {f"{T:g}": outside[T] for T in horizons},
        # the control sets are nested, so the BRTs are up to the scheme's numerical error
        "rovercore_nodes_outside_box_crown": {f"{T:g}": int((masks["rovercore"][T] & ~masks["box_crown"][T]).sum())
                                              for T in horizons},
        "falsified_outside_rule": "beyond_margin: falsified nodes with V > one cell diagonal x |grad V| (must be 0); "
                                  "without_margin: falsified nodes the grid puts just outside the BRT",
        "falsifier": {"candidates_tried": tried, "method": "value-guided worst case on the rovercore BRT "
                      "and one node around it", "dt": cfg.falsify_dt},
        "published": {"note": "published in the paper (REFERENCE 2.3), NOT recomputed here; NNV 2.0 is MATLAB",
                      "T": sorted(PUBLISHED), "paper_hj": [PUBLISHED[T][0] for T in sorted(PUBLISHED)],
                      "nnv": [PUBLISHED[T][1] for T in sorted(PUBLISHED)]},
        "obstacle_cylinder_volume": float(np.pi * cfg.obstacle[2] ** 2 * (cfg.hi[2] - cfg.lo[2])),
        "grid": grid.describe(), "cell_volume": cv, "accuracy": cfg.accuracy,
        "outside": "exit: leaving the domain is not failure (REFERENCE 2.2 / 2.3, and the set-based peers' "
                   "problem); the HJ boundary is extrapolated, nothing outside the domain is modelled",
        "scheme": ", ".join(f"{k} {v}" for k, v in vers["rovercore"].description["scheme"].items()),
        "answers": {**answers, "immrax": "conservative (set-based over-approximation)",
                    "falsified": "proven unsafe (lower bound on the true BRT)"},
        "immrax": immrax_info,
        "nn_training": nn_report,
        "cache": {"mpc_labels": "hit" if data_hit else "computed", "nn": "hit" if nn_hit else "computed"},
        "config": asdict(cfg),
    }
    timings["total_s"] = time.perf_counter() - t_all
    summary["timings"] = timings
    if out is not None:
        os.makedirs(out, exist_ok=True)
        _save_masks(out, grid, horizons, masks, summary)
        _figure(out, grid, horizons, masks, cfg)
        _figure_volumes(out, summary)
        cache.save_json(summary, os.path.join(out, "summary.json"))
        _html(out, summary)
        summary["run_dir"] = out
    return summary


def _save_masks(out, grid, horizons, masks, summary):
    import xarray as xr

    from ...value import save_dataset

    names = ("p_x", "p_y", "theta")
    coords = {"T": np.asarray(horizons)} | {nm: ax for nm, ax in zip(names, grid.axes)}
    ds = xr.Dataset({m: (("T",) + names, np.stack([masks[m][T] for T in horizons]).astype(np.int8))
                     for m in METHODS}, coords=coords)
    ds.attrs.update({"description": "BRT masks (1 = in the BRT) per method and horizon",
                     "grid": str(grid.describe()), "scheme": summary["scheme"], "accuracy": summary["accuracy"],
                     "answers": str(summary["answers"])})
    save_dataset(ds, os.path.join(out, "brts.nc"))


def _figure(out, grid, horizons, masks, cfg):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k0 = int(np.argmin(np.abs(grid.axes[2])))
    colors = {"falsified": "tab:green", "rovercore": "tab:blue", "box_crown": "tab:orange",
              "box_crown_ibp": "tab:red", "box_ibp": "tab:brown", "immrax": "tab:purple"}
    n = len(horizons)
    cols = min(3, n)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.6 * rows), squeeze=False, layout="constrained")
    for ax, T in zip(axes.flat, horizons):
        for m in METHODS:
            M = masks[m][T][:, :, k0].astype(float)
            if M.any() and not M.all():
                ax.contour(grid.axes[0], grid.axes[1], M.T, levels=[0.5], colors=[colors[m]],
                           linestyles="--" if m in ("falsified", "immrax") else "-", linewidths=1.2)
        ax.add_patch(plt.Circle(cfg.obstacle[:2], cfg.obstacle[2], color="grey", alpha=0.5))
        ax.set_title(f"T = {T:g} s")
        ax.set_aspect("equal")
        ax.set_xlim(cfg.lo[0] + 6, cfg.hi[0])
        ax.set_ylim(cfg.lo[1], cfg.hi[1])
        ax.set_xlabel("p_x (m)")
        ax.set_ylabel("p_y (m)")
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    for m in METHODS:
        axes.flat[0].plot([], [], color=colors[m], ls="--" if m in ("falsified", "immrax") else "-", label=m)
    axes.flat[0].legend(fontsize=7, loc="lower left")
    fig.suptitle("BRT boundaries at theta = 0 (same network, same error bound)")
    cache.save_figure(fig, os.path.join(out, "brt_boundaries.png"))


def _figure_volumes(out, summary):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for m in METHODS:
        ax.plot(summary["T"], summary["volume"][m], "o-", label=m)
    p = summary["published"]
    ax.plot(p["T"], p["paper_hj"], "k:", marker="x", label="paper HJ (published)")
    ax.plot(p["T"], p["nnv"], "k--", marker="x", label="NNV 2.0 (published)")
    ax.set_xlabel("horizon T (s)")
    ax.set_ylabel("BRT volume (m$^2$ rad)")
    ax.set_yscale("log")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    cache.save_figure(fig, os.path.join(out, "volumes.png"))


def table_rows(summary) -> list[str]:
    """The volume table as text lines (also used by the CLI)."""
    head = f"{'T (s)':>6} " + " ".join(f"{m:>14}" for m in METHODS) + "   | published: paper HJ   NNV"
    rows = [head]
    for i, T in enumerate(summary["T"]):
        cells = []
        for m in METHODS:
            v, r = summary["volume"][m][i], summary["ratio_to_rovercore"][m][i]
            cells.append(f"{v:7.1f} ({r:4.2f}x)" if m != "rovercore" else f"{v:14.1f}")
        pub = PUBLISHED.get(round(T, 3))
        rows.append(f"{T:>6g} " + " ".join(f"{c:>14}" for c in cells) +
                    (f"   | {pub[0]:>9.1f} {pub[1]:>7.1f}" if pub else "   |         -       -"))
    return rows


def _html(out, summary):
    import html

    esc = html.escape
    head = "".join(f"<th>{m}</th>" for m in METHODS)
    body = ""
    for i, T in enumerate(summary["T"]):
        cells = "".join(f"<td>{summary['volume'][m][i]:.1f} ({summary['ratio_to_rovercore'][m][i]:.2f}x)</td>"
                        for m in METHODS)
        pub = PUBLISHED.get(round(T, 3))
        pubs = f"<td>{pub[0]:.1f}</td><td>{pub[1]:.1f}</td>" if pub else "<td>-</td><td>-</td>"
        body += f"<tr><td>{T:g}</td>{cells}{pubs}</tr>"
    order = "".join(f"<li>T = {T}: {esc(', '.join(k for k, v in o.items() if not v) or 'all orderings hold')}</li>"
                    for T, o in summary["ordering"].items())
    t = summary["timings"]
    doc = f"""<!doctype html><html><head><meta charset="utf-8"><title>rovercore compare</title>
<style>body{{font-family:sans-serif;max-width:70em;margin:auto}} td,th{{padding:2px 8px;text-align:right}}
table{{border-collapse:collapse}} tr:nth-child(even){{background:#f2f2f2}}</style></head><body>
<h1>HJ verification vs set-based verification</h1>
<p>Dubins car, obstacle {esc(str(summary['config']['obstacle']))}, error bound {esc(str(summary['config']['error']))},
grid {esc(str(summary['grid']['shape']))}, {esc(summary['scheme'])} ({esc(summary['accuracy'])}).
Volumes in m<sup>2</sup> rad (node count x cell volume {summary['cell_volume']:.6f}), ratio to rovercore in brackets.
The obstacle cylinder alone is {summary['obstacle_cylinder_volume']:.2f}.</p>
<table><tr><th>T (s)</th>{head}<th>paper HJ*</th><th>NNV 2.0*</th></tr>{body}</table>
<p>* published in the paper (REFERENCE 2.3), not recomputed here.</p>
<h2>Answers</h2><ul>{''.join(f'<li><b>{esc(k)}</b>: {esc(v)}</li>' for k, v in summary['answers'].items())}</ul>
<h2>Orderings that fail</h2><ul>{order}</ul>
<p>Falsified nodes outside the rovercore BRT: {esc(str(summary['falsified_outside_rovercore']))}</p>
<h2>Set-based peer</h2><p>{esc(str(summary['immrax']))}</p>
<img src="brt_boundaries.png" style="max-width:100%"><img src="volumes.png">
<p>Timings (s): {esc(', '.join(f'{k} {v:.1f}' for k, v in t.items()))}</p></body></html>"""
    path = os.path.join(out, "report.html")
    with open(path + ".tmp", "w") as fh:
        fh.write(doc)
    os.replace(path + ".tmp", path)
