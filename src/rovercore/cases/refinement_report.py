"""The three-valued verdict of ``rovercore.refine`` in a case study's report: a table of the
classes and a figure of them on a 2-D slice of the coarse grid (shared by the rover and taxiing
cases). Files are written atomically (``_util``)."""

from __future__ import annotations

import html
import os

import numpy as np

from .. import _util
from ..refinement import CLASSES, SAFE, UNRESOLVED, UNSAFE, Refinement

__all__ = ["parse_factors", "classes_table", "figure_classes", "lines"]


def parse_factors(factor) -> tuple[float, ...]:
    """The refinement factors of a ``--refine`` value: one ratio r gives (r, r^2) (three grids:
    the observed convergence order); several comma-separated numbers are used as given. None or
    empty: no refinement, ()."""
    if factor is None or factor == "" or factor == ():
        return ()
    if isinstance(factor, str):
        try:
            vals = tuple(float(s) for s in factor.split(","))
        except ValueError:
            raise ValueError(f"--refine takes a ratio > 1 (e.g. 1.5) or increasing factors (1.5,2.25), got {factor!r}")
    else:
        vals = tuple(float(v) for v in np.atleast_1d(factor))
    if len(vals) == 1:
        vals = (vals[0], vals[0] ** 2)
    if any(not v > 1 for v in vals) or any(b <= a for a, b in zip(vals, vals[1:])):
        raise ValueError(f"--refine takes a ratio > 1 (e.g. 1.5) or increasing factors > 1, got {factor!r}")
    return vals


def lines(label: str, record: dict) -> list[str]:
    """Report lines of a refinement's ``to_json()`` record."""
    n, vol = record["counts"], record["volumes"]
    shapes = " -> ".join("x".join(map(str, g["shape"])) for g in record["grids"])
    out = [f"{label} refinement ({'band' if record['band'] else 'global'}; grids {shapes}): "
           + ", ".join(f"{k} {n[k]} nodes ({vol[k]:.4g})" for k in ("safe", "unsafe", "unresolved"))]
    conv = record["convergence"]
    out.append(f"  convergence order near V = 0: " + (f"{conv['order']:.2f}" if conv.get("order") is not None
                                                       else conv.get("note", "not estimated")))
    s = record["soundness"]
    if s["falsified"]:
        out.append(f"  falsified states inside 'safe': {s['falsified_in_safe']} (must be 0); unresolved "
                   f"{s['falsified_in_unresolved']}, unsafe {s['falsified_in_unsafe']}")
    return out


def classes_table(records: dict, units: str) -> str:
    """An HTML table: one row per refinement record (label -> ``to_json()``), the node counts
    and volumes of the three classes, the order and the falsified states inside "safe"."""
    esc = html.escape
    rows = []
    for label, r in records.items():
        n, vol, s = r["counts"], r["volumes"], r["soundness"]
        order = r["convergence"].get("order")
        rows.append("<tr><td>" + esc(str(label)) + "</td>" + "".join(
            f"<td>{n[k]} ({vol[k]:.4g})</td>" for k in ("safe", "unsafe", "unresolved"))
            + f"<td>{'-' if order is None else f'{order:.2f}'}</td>"
            + f"<td>{s['falsified_in_safe'] if s['falsified'] else '-'}</td></tr>")
    return ("<table><tr><th></th><th>safe: nodes (volume, " + esc(units) + ")</th><th>unsafe</th><th>unresolved</th>"
            "<th>observed order</th><th>falsified in safe</th></tr>" + "".join(rows) + "</table>"
            "<p>Safe: V above its margin (cell diagonal x |grad V|) on every grid; unsafe: in the BRT on every grid "
            "or falsified; unresolved: the grids disagree or |V| lies within a margin "
            "(docs/concepts/refinement.md).</p>")


def figure_classes(out: str, name: str, refinement: Refinement, axes=(0, 1), fixed: dict | None = None,
                   labels=("x0", "x1"), title: str = "", extra=None) -> str:
    """The classes on the coarse grid's 2-D slice through ``axes`` (the other axes at the
    nodes nearest ``fixed`` {axis: value}), written to ``out``/``name``. ``extra(ax)`` draws on top."""
    import matplotlib  # deferred: matplotlib is heavy and only the figures need it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # deferred with matplotlib, after choosing the backend
    from matplotlib.colors import ListedColormap  # deferred with matplotlib

    g = refinement.grid
    idx = []
    for i in range(g.ndim):
        if i in axes:
            idx.append(slice(None))
        else:
            v = (fixed or {}).get(i, 0.0)
            idx.append(int(np.argmin(np.abs(g.axes[i] - v))))
    c = np.asarray(refinement.classes)[tuple(idx)]
    if axes[0] > axes[1]:
        c = c.T
    fig, ax = plt.subplots(figsize=(9, 4.5), layout="constrained")
    cmap = ListedColormap(["#d7301f", "#fdcc8a", "#2b8cbe"])  # unsafe, unresolved, safe
    ax.pcolormesh(g.axes[axes[0]], g.axes[axes[1]], c.T, cmap=cmap, vmin=UNSAFE - 0.5, vmax=SAFE + 0.5,
                  shading="nearest")
    for code, col in ((UNSAFE, "#d7301f"), (UNRESOLVED, "#fdcc8a"), (SAFE, "#2b8cbe")):
        ax.plot([], [], "s", color=col, ms=10, label=CLASSES[code])
    if extra is not None:
        extra(ax)
    ax.set_xlabel(labels[0])
    ax.set_ylabel(labels[1])
    ax.set_title(title or "three-valued verdict by refinement")
    ax.legend(fontsize=8, loc="lower left")
    return _util.write_figure(fig, os.path.join(out, name))
