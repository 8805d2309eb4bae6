"""The comparison's run directory: the BRT masks (brts.nc), two figures and the HTML report."""

from __future__ import annotations

import html
import os

import numpy as np
import xarray as xr

from ..._util import write_figure, write_json, write_text
from ...grid import Grid
from ...value import save_dataset
from .result import METHODS, PUBLISHED, SetComparisonResult

__all__ = ["write_run", "save_masks", "figure_boundaries", "figure_volumes", "html_report"]

COLORS = {"falsified": "tab:green", "rovercore": "tab:blue", "box_crown": "tab:orange",
          "box_crown_ibp": "tab:red", "box_ibp": "tab:brown", "immrax": "tab:purple"}
DASHED = ("falsified", "immrax")  # the two that are not HJ BRTs of a control set


def _pyplot():
    import matplotlib  # deferred: matplotlib is heavy and only the figures need it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # deferred with matplotlib

    return plt


def write_run(out: str, result: SetComparisonResult, grid: Grid) -> None:
    """Write brts.nc, brt_boundaries.png, volumes.png, summary.json and report.html into ``out``."""
    os.makedirs(out, exist_ok=True)
    summary = result.to_json()
    save_masks(os.path.join(out, "brts.nc"), grid, result)
    figure_boundaries(os.path.join(out, "brt_boundaries.png"), grid, result)
    figure_volumes(os.path.join(out, "volumes.png"), summary)
    write_json(os.path.join(out, "summary.json"), summary)
    write_text(os.path.join(out, "report.html"), html_report(summary))


def save_masks(path: str, grid: Grid, result: SetComparisonResult) -> str:
    """The BRT masks as netCDF: one int8 variable per method (1 = in the BRT), dims (T, p_x, p_y, theta)."""
    names = ("p_x", "p_y", "theta")
    horizons = result.horizons
    coords = {"T": np.asarray(horizons)} | {nm: ax for nm, ax in zip(names, grid.axes)}
    ds = xr.Dataset({m: (("T",) + names, np.stack([result.masks[m][T] for T in horizons]).astype(np.int8))
                     for m in METHODS}, coords=coords)
    ds.attrs.update({"description": "BRT masks (1 = in the BRT) per method and horizon",
                     "grid": str(grid.describe()), "scheme": result.scheme, "accuracy": result.config.accuracy,
                     "answers": str(result.answers)})
    return save_dataset(ds, path)


def figure_boundaries(path: str, grid: Grid, result: SetComparisonResult) -> str:
    """Each method's BRT boundary in the theta = 0 slice, one panel per horizon (axes in m)."""
    plt = _pyplot()
    cfg, horizons = result.config, result.horizons
    k0 = int(np.argmin(np.abs(grid.axes[2])))
    n = len(horizons)
    cols = min(3, n)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.6 * rows), squeeze=False, layout="constrained")
    for ax, T in zip(axes.flat, horizons):
        for m in METHODS:
            M = result.masks[m][T][:, :, k0].astype(float)
            if M.any() and not M.all():
                ax.contour(grid.axes[0], grid.axes[1], M.T, levels=[0.5], colors=[COLORS[m]],
                           linestyles="--" if m in DASHED else "-", linewidths=1.2)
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
        axes.flat[0].plot([], [], color=COLORS[m], ls="--" if m in DASHED else "-", label=m)
    axes.flat[0].legend(fontsize=7, loc="lower left")
    fig.suptitle("BRT boundaries at theta = 0 (same network, same error bound)")
    return write_figure(fig, path)


def figure_volumes(path: str, summary: dict) -> str:
    """BRT volume (m^2 rad, log scale) against the horizon (s) per method, with the published columns."""
    plt = _pyplot()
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
    return write_figure(fig, path)


def html_report(summary: dict) -> str:
    """The HTML report of a summary (``SetComparisonResult.to_json()``): table, answers, checks."""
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
    return f"""<!doctype html><html><head><meta charset="utf-8"><title>rovercore compare</title>
<style>body{{font-family:sans-serif;max-width:70em;margin:auto}} td,th{{padding:2px 8px;text-align:right}}
table{{border-collapse:collapse}} tr:nth-child(even){{background:#f2f2f2}}</style></head><body>
<h1>HJ verification vs set-based verification</h1>
<p>Dubins car, obstacle {esc(str(summary['config']['obstacle']))}, error bound {esc(str(summary['config']['error']))},
grid {esc(str(summary['grid']['shape']))}, {esc(summary['scheme'])} ({esc(summary['accuracy'])}).
Volumes in m<sup>2</sup> rad (node count x cell volume {summary['cell_volume']:.6f}), ratio to rovercore in brackets.
The obstacle cylinder alone is {summary['obstacle_cylinder_volume']:.2f}.</p>
<table><tr><th>T (s)</th>{head}<th>paper HJ*</th><th>NNV 2.0*</th></tr>{body}</table>
<p>* published in the paper (Appendix A), not recomputed here.</p>
<h2>Answers</h2><ul>{''.join(f'<li><b>{esc(k)}</b>: {esc(v)}</li>' for k, v in summary['answers'].items())}</ul>
<h2>Orderings that fail</h2><ul>{order}</ul>
<p>Falsified nodes outside the rovercore BRT: {esc(str(summary['falsified_outside_rovercore']))}</p>
<h2>Set-based peer</h2><p>{esc(str(summary['immrax']))}</p>
<img src="brt_boundaries.png" style="max-width:100%"><img src="volumes.png">
<p>Timings (s): {esc(', '.join(f'{k} {v:.1f}' for k, v in t.items()))}</p></body></html>"""
