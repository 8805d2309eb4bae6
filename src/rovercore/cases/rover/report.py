"""Figures, data files and the HTML report of the rover case (``rovercore.cases.rover``).

Every file is written through a temporary name and a rename (``_util.write_figure``,
``_util.write_npz``, ``_util.write_json``, ``value.save_dataset``).
"""

from __future__ import annotations

import html
import json
import os

import jax.numpy as jnp
import numpy as np

from ... import _util
from ...value import grid_dataset, save_dataset
from ..refinement_report import classes_table
from .config import OBSTACLES

__all__ = ["figure_brts", "figure_rollouts", "figure_nn", "figure_mc", "figure_solver_path", "figure_lights",
           "write_results", "write_html"]


def _plt():
    """matplotlib's pyplot on the Agg backend."""
    import matplotlib  # deferred: matplotlib is heavy and only the figures need it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # deferred with matplotlib, after choosing the backend

    return plt


def _scene(ax, obstacles, goal, plt):
    for (cx, cy, r) in obstacles:
        ax.add_patch(plt.Circle((cx, cy), r, color="grey", alpha=0.5))
    ax.plot(*goal, "*", color="gold", ms=12, mec="k")
    ax.set_aspect("equal")
    ax.set_xlim(0, 20)
    ax.set_ylim(-5, 5)
    ax.set_xlabel("p_x (m)")


def figure_brts(out, grid, brts: dict, horizons) -> str:
    """The BRT boundaries (V = 0) at theta = 0 of both controllers for every horizon;
    ``brts``: {(name, T): Verification}."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(11, 5))
    cmap = plt.get_cmap("plasma")
    k0 = int(np.argmin(np.abs(grid.axes[2])))
    for i, T in enumerate(horizons):
        col = cmap(i / max(len(horizons) - 1, 1))
        for name, ls in (("nn", "-"), ("mpc", "--")):
            V = np.asarray(brts[(name, T)].value.values[-1])[:, :, k0]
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
    return _util.write_figure(fig, os.path.join(out, "brts.png"))


def figure_rollouts(out, rollouts: dict) -> str:
    """The worst-case rollouts ({name: [rollout dict]}, ``baselines.Counterexamples.rollouts``):
    true states solid, estimates dotted."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(14, 4.5), sharey=True)
    for ax, (name, rs) in zip(axes, rollouts.items()):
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
    return _util.write_figure(fig, os.path.join(out, "counterexamples.png"))


def figure_nn(out, grid, net, cs, t: float, nominal_runs, obstacles, goal) -> str:
    """The NN's control-set lower bound, nominal output and upper bound over (p_x, p_y) at
    theta = 0 and forward time t, and NN rollouts under perfect estimation."""
    plt = _plt()
    k0 = int(np.argmin(np.abs(grid.axes[2])))
    ti = int(np.argmin(np.abs(np.asarray(cs.times) - t)))
    lo = np.asarray(cs.lo[ti])[:, :, k0, 0]
    hi = np.asarray(cs.hi[ti])[:, :, k0, 0]
    X, Y = np.meshgrid(grid.axes[0], grid.axes[1], indexing="ij")
    nom = np.clip(np.asarray(net(jnp.asarray(np.stack([X, Y, np.zeros_like(X)], -1), jnp.float32)))[..., 0], -1, 1)
    fig, axes = plt.subplots(2, 2, figsize=(13, 6.5), layout="constrained")
    for ax, (title, F) in zip(axes.flat, (("lower bound", lo), ("nominal output", nom), ("upper bound", hi))):
        im = ax.pcolormesh(grid.axes[0], grid.axes[1], F.T, vmin=-1, vmax=1, cmap="coolwarm", shading="auto")
        _scene(ax, obstacles, goal, plt)
        ax.set_title(f"NN {title}, theta = 0, t = {float(np.asarray(cs.times)[ti]):.2f} s")
        ax.set_ylabel("p_y (m)")
    fig.colorbar(im, ax=axes[:, 0].tolist() + [axes[0, 1]], label="turn rate w (rad/s)", shrink=0.8)
    ax = axes[1, 1]
    _scene(ax, obstacles, goal, plt)
    for k, r in enumerate(nominal_runs):
        x = np.asarray(r["x"])
        ax.plot(x[:, 0], x[:, 1], color=plt.get_cmap("tab10")(k),
                label=f"start {k + 1}: " + ("collides" if r["collided"] else
                                            "reaches goal" if r["reached_goal"] else "safe, goal not reached"))
        ax.plot(*r["x0"][:2], "o", color=plt.get_cmap("tab10")(k))
    ax.set_title("NN under perfect estimation")
    ax.legend(fontsize=6)
    return _util.write_figure(fig, os.path.join(out, "nn_bounds.png"))


def figure_mc(out, grid, ver, states, mc, adv, n_side: int, obstacles, goal, exact_brt=None) -> str:
    """The T-max value function at theta = 0 with our BRT boundary and the Monte Carlo and
    adversarial unsafe boundaries on the sampled states (and the exact-range BRT's boundary,
    dotted, when given)."""
    plt = _plt()
    k0 = int(np.argmin(np.abs(grid.axes[2])))
    V = np.asarray(ver.value.values[-1])[:, :, k0]
    fig, ax = plt.subplots(figsize=(11, 5.2), layout="constrained")
    lim = float(np.max(np.abs(V)))
    im = ax.pcolormesh(grid.axes[0], grid.axes[1], V.T, cmap="RdBu", vmin=-lim, vmax=lim, shading="auto")
    fig.colorbar(im, ax=ax, label=f"V(x, 0), horizon {ver.horizon:g} s")
    ax.contour(grid.axes[0], grid.axes[1], V.T, levels=[0.0], colors="k", linewidths=1.5)
    xs = np.linspace(0, 20, n_side)
    ys = np.linspace(-5, 5, n_side)
    for res, col, name in ((mc, "lime", "Monte Carlo"), (adv, "magenta", "adversarial")):
        M = np.zeros((n_side, n_side))
        ix = np.clip(np.rint((states[:, 0] - xs[0]) / (xs[1] - xs[0])).astype(int), 0, n_side - 1)
        iy = np.clip(np.rint((states[:, 1] - ys[0]) / (ys[1] - ys[0])).astype(int), 0, n_side - 1)
        M[ix, iy] = res.falsified.astype(float)
        M[M == 0] = 0.0
        if M.any():
            ax.contour(xs, ys, M.T, levels=[0.5], colors=[col], linewidths=1.2, linestyles="--")
        ax.plot([], [], "--", color=col, label=f"{name}: unsafe states found")
    ax.plot([], [], "k-", label="rovercore BRT boundary (V = 0)")
    if exact_brt is not None:
        Ve = np.asarray(exact_brt.value.values[-1])[:, :, k0]
        ax.contour(grid.axes[0], grid.axes[1], Ve.T, levels=[0.0], colors="k", linewidths=1.0, linestyles=":")
        ax.plot([], [], "k:", label="BRT of the exact-range control set (diagnostic)")
    _scene(ax, obstacles, goal, plt)
    ax.set_ylabel("p_y (m)")
    ax.set_title("MPC, lights off: value function, BRT and sampling baselines at theta = 0")
    ax.legend(fontsize=7, loc="lower left")
    return _util.write_figure(fig, os.path.join(out, "monte_carlo.png"))


def figure_solver_path(out, summary: dict, paths: dict, obstacles, goal) -> str:
    """The solver's inclusion from its deepest unfalsified state: the paths of both box readings
    (red dots: steps whose control the table cannot produce at that state), and along the
    cell-hull path its control against the table's exact range over the error box."""
    plt = _plt()
    fig, (a, b) = plt.subplots(1, 2, figsize=(13, 4.2), layout="constrained")
    _scene(a, obstacles, goal, plt)
    for name, col, ls in (("cell_hull", "tab:red", "-"), ("interpolated", "tab:blue", "--")):
        p = paths[name]
        k = p["steps_to_min"]
        o = np.flatnonzero(p["outside"][:k])
        a.plot(p["states"][o, 0], p["states"][o, 1], "o", color="red", ms=2.5, alpha=0.35, mew=0)
        x = p["states"][:k + 1]
        a.plot(x[:, 0], x[:, 1], ls, color=col, lw=1.2,
               label=f"{name.replace('_', ' ')} boxes: min l {p['min_l']:+.3f} m, {p['outside_steps']} of {k} "
                     "steps outside")
    x0 = summary["x0"]
    a.plot(x0[0], x0[1], "ko", ms=4)
    a.plot([], [], "o", color="red", ms=2.5, alpha=0.35, label="control outside the table's range there")
    a.set_xlim(max(0, x0[0] - 4), min(20, x0[0] + 4))
    a.set_ylim(max(-5, x0[1] - 3), min(5, x0[1] + 3))
    a.set_ylabel("p_y (m)")
    a.set_title(f"solver's model from ({x0[0]:.2f}, {x0[1]:.2f}, {x0[2]:.2f}), V = {summary['V']:+.2f}; "
                f"falsifiers' lowest l {summary['falsifiers_min_l']:+.3f} m", fontsize=9)
    a.legend(fontsize=7)
    p = paths["cell_hull"]
    k = max(p["steps_to_min"], 1)
    t = p["times"][:k]
    b.fill_between(t, p["range_lo"][:k, 0], p["range_hi"][:k, 0], color="grey", alpha=0.4,
                   label="table's range over the error box at the state")
    b.plot(t, p["u"][:k, 0], color="tab:red", lw=1, label="cell-hull model's control")
    b.set_xlabel("t (s)")
    b.set_ylabel("w (rad/s)")
    b.set_title(f"cell-hull path: {p['outside_steps']} of {k} steps outside the range (by up to "
                f"{p['max_excess']:.2f} rad/s)", fontsize=9)
    b.legend(fontsize=7)
    return _util.write_figure(fig, os.path.join(out, "solver_path.png"))


def figure_lights(out, lights: dict, obstacles, goal, grid=None) -> str:
    """Lights-policy rollouts (worst-case errors while off) of ``lights`` ({name: LightsPolicy});
    yellow dots: lights switched on. With ``grid``, the background is d(x), the longest safe
    lights-off time, on the theta slice nearest 0 (the rollouts' headings vary: a guide, not their d)."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(lights), figsize=(7 * len(lights), 4.2), squeeze=False, layout="constrained")
    for ax, (name, L) in zip(axes.flat, lights.items()):
        if grid is not None:
            k0 = int(np.argmin(np.abs(np.asarray(grid.axes[2]))))
            d = np.asarray(L.maps["lights_off_duration"])[:, :, k0]
            im = ax.pcolormesh(grid.axes[0], grid.axes[1], d.T, shading="nearest", cmap="Blues", vmin=0,
                               vmax=max(L.taus))
            fig.colorbar(im, ax=ax, shrink=0.8,
                         label=f"safe lights-off time d(x) (s), θ = {float(grid.axes[2][k0]):.2f}")
        _scene(ax, obstacles, goal, plt)
        for k, r in enumerate(L.runs):
            x = np.asarray(r["x"])
            e = r.get("end_step", len(x) - 1)
            c = plt.get_cmap("tab10")(k)
            ax.plot(x[:e + 1, 0], x[:e + 1, 1], color=c, lw=1.2,
                    label=f"start {k + 1}" + (" (collides)" if r["collided"] else "")
                    + (" (collides after the goal)" if r.get("collided_after_mission") else ""))
            # after the mission (goal reached): faint, the policy is no longer in force
            ax.plot(x[e:, 0], x[e:, 1], color=c, lw=0.6, alpha=0.3)
            p = np.asarray(r["lights_on_points"]).reshape(-1, 3)
            if len(p):
                ax.plot(p[:, 0], p[:, 1], "o", color="yellow", mec="k", mew=0.4, ms=4)
        ax.plot([], [], "o", color="yellow", mec="k", label="lights on")
        ax.set_title(f"{name.upper()} lights policy: {L.summary['collisions']} collisions, lights on "
                     f"{100 * L.summary['lights_on_fraction']:.1f} % of the mission time")
        ax.set_ylabel("p_y (m)")
        ax.legend(fontsize=6)
    return _util.write_figure(fig, os.path.join(out, "lights.png"))


def write_results(out, vers: dict, falsifiers: dict, best, brt_slice, lights: dict, grid, meta: dict) -> dict:
    """The run's numbers as data beside the figures (no pickles: zarr, netCDF, npz, JSON).

    * ``values/<controller>_T<T>.zarr`` for every (controller, T) of ``vers``: the
      Verification (V over solver time s = t - T, horizon, exact or conservative, control
      set, scheme and grid in its attributes); ``rovercore.verification.load`` reads it back.
    * ``falsification.npz``: the theta = 0 slice's ``states`` (B, 3), ``value`` (B,) V(x, 0)
      of the reported T-max MPC BRT, ``min_l_<falsifier>`` (B,) for each of ``falsifiers``
      ({name: Falsification} on the same states; Monte Carlo also ``min_l_monte_carlo_<N>``
      at its snapshots), ``confirmed_<falsifier>`` (B,) (the replay confirmed its witness) and
      ``replay_min_l_<falsifier>`` (B,), and for the F states that ``best`` (their best_of)
      falsified (min l <= 0, confirmed): ``falsified_index`` (F,) and ``errors`` (F, K, 3),
      the error signal held over each piece of ``dt`` that drives the true state into
      failure (replayable with ``falsify.simulate`` and ``falsify.replay``); ``meta``: JSON text.
    * ``lights`` ({controller: LightsPolicy}) gives ``lights_<controller>.nc``:
      ``lights_off_duration`` d(x) (s) on the grid (the largest tau whose lights-off BRT
      leaves x out, 0 if none) and ``lights_on_value`` V of the
      lights-on BRT at t = 0; ``lights_runs.json``: the lights policy's runs.

    Returns {what: path relative to ``out``}.
    """
    saved = {}
    for (name, T), ver in vers.items():
        rel = os.path.join("values", f"{name}_T{T:g}.zarr")
        ver.save(os.path.join(out, rel))
        saved[f"brt_{name}_T{T:g}"] = rel
    if best.errors.ndim != 3:
        raise ValueError("write_results needs the error signals of the best falsifier (keep_errors)")
    arrays = {"states": np.asarray(best.states, np.float32), "value": np.asarray(brt_slice, np.float32)}
    for name, f in falsifiers.items():
        arrays[f"min_l_{name}"] = np.asarray(f.min_l, np.float32)
        arrays[f"confirmed_{name}"] = np.asarray(f.confirmed, bool)
        arrays[f"replay_min_l_{name}"] = np.asarray(f.replay_min_l, np.float64)
        for N, m in f.snapshots.items():
            arrays[f"min_l_{name}_{N}"] = np.asarray(m, np.float32)
            arrays[f"confirmed_{name}_{N}"] = np.asarray(f.snapshot_confirmed[N], bool)
    idx = np.flatnonzero(best.falsified)
    arrays["falsified_index"] = idx
    arrays["errors"] = np.asarray(best.errors, np.float32)[idx]
    arrays["meta"] = np.asarray(json.dumps({**meta, "dt": best.dt, "best_of": best.method,
                                            "falsified": "min_l <= 0 on the simulated loop, confirmed by falsify.replay",
                                            "replay_margin": best.replay_margin}))
    _util.write_npz(os.path.join(out, "falsification.npz"), arrays)
    saved["falsification"] = "falsification.npz"
    for name, L in lights.items():
        ds = grid_dataset(grid, {k: np.asarray(L.maps[k], np.float32) for k in ("lights_off_duration",
                                                                                  "lights_on_value")})
        ds.attrs.update(taus=json.dumps(L.taus), rule=L.summary["rule"],
                        units="lights_off_duration in s; x0, x1 in m, x2 in rad")
        rel = f"lights_{name}.nc"
        save_dataset(ds, os.path.join(out, rel))
        saved[f"lights_{name}"] = rel
    if lights:
        saved["lights_runs"] = os.path.basename(_util.write_json(os.path.join(out, "lights_runs.json"),
                                                                 {k: v.runs for k, v in lights.items()}))
    return saved


def write_html(out, summary: dict, figures: list[str]) -> str:
    """``report.html`` in ``out``: the summary's numbers in words and tables, and the figures."""
    esc = html.escape
    vol = summary["brt_volume"]
    Ts = list(vol["mpc"])
    rows = "".join(f"<tr><td>{T}</td><td>{vol['mpc'][T]:.2f}</td><td>{vol['nn'][T]:.2f}</td></tr>" for T in Ts)

    ex = summary.get("exact_range_brt")
    exact_range = "" if not ex else (
        "<p>What the exact-range control set shows: with the exact range of the table's interpolant over the box as the "
        f"control set (a diagnostic; the touched cells reach up to one cell further), the T = {ex['horizon']:g} s "
        f"BRT has volume {ex['volume']:.1f} m<sup>2</sup> rad and holds {ex['slice_states_in_brt']} of the slice's "
        f"states. Of the {ex['unfalsified']} states of the reported BRT that no falsifier reached, "
        f"{ex['unfalsified_outside_it']} lie outside it (the touched cells' padding). The exact-range BRT grows on "
        "finer grids and the falsifiers do not reach it either (docs/cases/rover.md, diagnostics). "
        f"It misses {ex['falsified_outside_it']} falsified states beyond the grid margin "
        f"({ex['falsified_outside_it_without_margin']} without it), which is why the padded set is the "
        "answer.</p>")

    def gap_text(g, which):
        return (f"Of the {g['brt_not_falsified']} states of the {which} that no falsifier reached, the solver's own "
                "model (the differential inclusion of its control boxes, steered by V; no error signal need realise "
                f"it) reaches failure from {g['reached_by_solver_model']}; from the other "
                f"{g['not_reached_by_solver_model']} not even that model does, so V there is lower than the model "
                "it was computed from supports along its own worst case: the grid solution's conservatism, "
                "not a missed counterexample. Evidence, not proof: the same steering misses "
                f"{g['falsified_not_reached_by_solver_model']} of the falsified states."
                + ("" if "cell_hull" not in g else
                   f" Reading each cell's box as the hull of its corners' boxes (both of the controller's choices "
                   f"open wherever it flips within the cell), the model reaches failure from "
                   f"{g['cell_hull']['reached_only_by_cell_hull']} more of them: pessimism at the grid's resolution "
                   f"of the control set; {g['cell_hull']['not_reached_by_cell_hull']} stay out of reach. That model "
                   f"misses {g['cell_hull']['falsified_not_reached']} falsified states and reaches "
                   f"{g['cell_hull']['reaches_outside_brt']} states outside the BRT (it allows more than the solve)."))

    gaps = "".join(f"<p>{esc(gap_text(g, w))}</p>" for g, w in (
        (summary.get("gap"), "reported BRT"), ((ex or {}).get("gap"), "exact-range BRT")) if g)

    sp = summary.get("solver_path")
    path_text = "" if not sp else (
        f"<p>One path of that model, from the unfalsified state of the {'exact-range' if sp['brt'] == 'exact_range' else 'reported'} "
        f"BRT with the lowest V ({', '.join(f'{v:.2f}' for v in sp['x0'])}; V = {sp['V']:+.2f}, the falsifiers' "
        f"lowest l there {sp['falsifiers_min_l']:+.3f}): reading the boxes as cell hulls it reaches l = "
        f"{sp['cell_hull']['min_l']:+.3f}, but {sp['cell_hull']['outside_steps']} of its "
        f"{sp['cell_hull']['steps_to_min']} steps to it use a control the table cannot produce at that state under "
        f"any admissible error (by up to {sp['cell_hull']['max_excess']:.2f} rad/s): a node's box used away from "
        f"the node. Interpolated, the path reaches l = {sp['interpolated']['min_l']:+.3f} "
        f"({sp['interpolated']['outside_steps']} steps outside the range).</p>")

    def counts(d):
        return (f"{d['falsified']} of {d['states']} states falsified; {d['falsified_outside_brt']} outside the BRT "
                f"(beyond the grid margin {d['margin']:.3f}; must be 0); {d['brt_not_falsified']} BRT states not "
                "falsified")

    lights = "".join(f"<li><b>{k.upper()}</b>: {v['collisions']} collisions in {len(summary['rollouts'][k])} runs "
                     f"(start to goal; after the goal, driving on: {v.get('collisions_after_mission', 0)}), "
                     f"lights on {100 * v['lights_on_fraction']:.1f} % of the mission time ({v['mission_time_s']:.1f} s "
                     f"in all, start to end; missions ended at: {v['missions_ended']}); always on: "
                     f"{v['always_on_collisions']} collisions (after the goal: "
                     f"{v.get('always_on_collisions_after_mission', 0)})</li>" for k, v in summary.get("lights", {}).items())
    bad = summary.get("unstable_solves", [])
    unstable = "" if not bad else (
        f'<p style="color:#b00"><b>{len(bad)} solve(s) look unstable</b> (V fell far below the range of l; '
        "their boundaries are not trustworthy): " + esc("; ".join(
            f"{b['controller']} " + (f"T = {b['horizon']} s" if "horizon" in b else "lights on" if b.get("lights_on")
                                     else f"lights-off tau = {b['lights_off_tau']} s") + f" (min V {b['min_value']:.3g})"
            for b in bad)) + "</p>")
    ref = summary.get("refinement")
    refined = "" if not ref else (
        f"<h2>Three-valued verdict by refinement (MPC, T = {ref['horizon']:g} s)</h2>"
        + classes_table({"MPC, all states at t = 0": ref}, "m^2 rad")
        + f"<p>The slice's {ref['soundness']['falsified']} falsified states: {ref['soundness']['falsified_in_safe']} "
        f"inside 'safe' (must be 0), {ref['soundness']['falsified_in_unresolved']} unresolved, "
        f"{ref['soundness']['falsified_in_unsafe']} unsafe. The slice's states by the grids alone: "
        f"{esc(str(ref['slice_states']))}.</p>")
    saved = "".join(f"<li>{esc(k)}: <code>{esc(v)}</code></li>" for k, v in summary.get("saved", {}).items())
    t = summary["timings"]
    imgs = "".join(f'<p><img src="{esc(os.path.basename(f))}" style="max-width:100%"></p>' for f in figures)
    doc = f"""<!doctype html><html><head><meta charset="utf-8"><title>rovercore rover</title>
<style>body{{font-family:sans-serif;max-width:70em;margin:auto}} td,th{{padding:2px 10px;text-align:right}}
table{{border-collapse:collapse}} tr:nth-child(even){{background:#f2f2f2}}</style></head><body>
<h1>Rover navigation in the dark</h1>
<p>Dubins rover, 7 obstacles, perception error growing as {esc(str(summary['config']['error_rate']))} t.
Grid {esc(str(summary['grid']['shape']))}, {esc(summary['accuracy'])}.</p>
<h2>BRT volumes (m<sup>2</sup> rad)</h2><table><tr><th>T (s)</th><th>MPC</th><th>NN</th></tr>{rows}</table>
<p>MPC: {esc(summary['answer']['mpc'])}.<br>NN: {esc(summary['answer']['nn'])}.<br>
Both BRTs are conservative (sound over-approximations) up to the grid's numerical error.</p>
{unstable}
<h2>Baselines on the theta = 0 slice (MPC, {summary['mc']['samples']} samples per state)</h2>
<ul><li>Monte Carlo: {esc(counts(summary['mc']))}</li><li>value-guided worst case: {esc(counts(summary['value_guided']))}</li>
<li>adversarial ({esc(summary['adversarial'].get('starts', ''))}): {esc(counts(summary['adversarial']))}</li>
<li>Monte Carlo falsified after 10^k samples: {esc(str(summary['mc']['snapshots_falsified']))}; ran as {esc(summary['mc'].get('method', 'monte carlo'))}</li></ul>
{refined}
{exact_range}
{gaps}
{path_text}
<h2>Counterexamples</h2><p>Worst-case rollouts from the six start states that collide, confirmed by the
independent replay (falsify.replay):
{esc(str(summary['counterexamples']))} (MPC: exact table provenance; NN: found by search).</p>
<h2>NN imitation</h2><p>Validation MSE {summary['nn_mse']:.4f}; under perfect estimation
{summary['nn_nominal']['reached_goal']} of 6 runs reach the goal, {summary['nn_nominal']['collisions']} collide.</p>
<h2>Lights policy</h2><ul>{lights}</ul>
{imgs}
<h2>Data</h2><ul>{saved}</ul>
<p>Timings (s): {esc(', '.join(f'{k} {v:.1f}' for k, v in t.items()))}</p></body></html>"""
    return _util.write_text(os.path.join(out, "report.html"), doc)
