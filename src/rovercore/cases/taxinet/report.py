"""Figures and the HTML report of the taxiing study, drawn from its summary
(``TaxiNetResult.to_json()``)."""

from __future__ import annotations

import html as _html
import json
import os

import numpy as np

from ..._util import write_figure, write_text

__all__ = ["figures", "html"]

DEG = np.pi / 180.0


def _plt():
    import matplotlib  # deferred: matplotlib is heavy and only the figures need it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # deferred with matplotlib

    return plt


def _save(fig, out, name):
    write_figure(fig, os.path.join(out, name))
    return name


def figures(out: str, config, summary: dict, verifications: dict, samples, x0,
            sd_verifications: dict | None = None) -> list[str]:
    """Draw the study's figures into ``out`` and return their file names: the error samples and
    bound against coverage, the BRT boundaries across coverages (with ``samples``, an
    ``ErrorSamples`` in m and rad), the design sweep's V(x0) over the gains and the worst-case
    trajectories (when the summary has them), and with a state-dependent study the bounds
    against p_x and the safe sets on the (p_x, theta) plane. ``verifications``: coverage ->
    Verification; ``sd_verifications``: the study's label -> Verification; ``x0``: the initial
    state in the grid's coordinates (m, rad)."""
    plt = _plt()
    names = []
    if samples is not None:
        e = samples.errors
        fig, ax = plt.subplots(1, 3, figsize=(14, 3.8))
        ax[0].hist(e[:, 0], bins=60, color="tab:blue")
        ax[0].set_xlabel("crosstrack error e_px (m)")
        ax[1].hist(e[:, 1] / DEG, bins=60, color="tab:orange")
        ax[1].set_xlabel("heading error e_theta (deg)")
        for a in ax[:2]:
            a.set_ylabel("count")
        cov = np.linspace(0.5, 0.9995, 200)
        b = np.array([samples.bound(c) for c in cov])
        ax[2].plot(cov, b[:, 0], label="e_px bound (m)")
        ax2 = ax[2].twinx()
        ax2.plot(cov, b[:, 1] / DEG, color="tab:orange", label="e_theta bound (deg)")
        ax[2].set_xlabel("coverage")
        ax[2].set_ylabel("m")
        ax2.set_ylabel("deg")
        ax[2].set_title("bound vs coverage")
        if summary.get("max_safe_coverage"):
            ax[2].axvline(summary["max_safe_coverage"], color="k", ls=":", label="max safe coverage")
        ax[2].legend(loc="upper left", fontsize=8)
        fig.suptitle(summary["error_source"])
        names.append(_save(fig, out, "errors.png"))

        fig, ax = plt.subplots(figsize=(7, 5))
        cmap = plt.get_cmap("viridis")
        covs = summary["coverages"]
        for k, c in enumerate(covs):
            ver = verifications[c]
            g = ver.grid
            V = np.asarray(ver.value.values[-1])
            if g.ndim == 3:
                V = V[:, 0, :]
            col = cmap(k / max(len(covs) - 1, 1))
            whole = bool(np.all(V <= 0))
            if not whole and np.any(V <= 0):
                ax.contour(g.axes[0], g.axes[-1] / DEG, V.T, levels=[0.0], colors=[col])
            ax.plot([], [], color=col, label=f"coverage {c}" + (" (BRT = whole grid)" if whole else ""))
        ax.plot(x0[0], x0[-1] / DEG, "r*", ms=14, label="x0")
        ax.set_xlabel("p_x (m)")
        ax.set_ylabel("theta (deg)")
        ax.set_title("BRT boundaries (V = 0) at t = 0 across coverages")
        ax.legend(fontsize=7, loc="upper right")
        names.append(_save(fig, out, "brt_coverages.png"))

    d = summary.get("design")
    if d:
        fig, ax = plt.subplots(figsize=(7, 5.5))
        V = np.array(d["value_x0"])
        a, b = np.array(d["a"]), np.array(d["b"])
        lim = config.half_width  # |V(x0)| beyond the failure margin carries no extra meaning
        im = ax.pcolormesh(b, a, np.clip(V, -lim, lim), cmap="RdBu", vmin=-lim, vmax=lim, shading="nearest")
        ax.contour(b, a, V, levels=[0.0], colors="k", linewidths=1)
        fig.colorbar(im, ax=ax, label="V(x0) (m, clipped to +-10); > 0 safe")
        marks = {"original": "k*", "safest": "g*"}
        for name, tr in summary.get("trajectories", {}).items():
            ax.plot(tr["b"], tr["a"], marks.get(name, "mo"), ms=12 if name in marks else 8, label=name)
        ax.set_xlabel("heading gain b")
        ax.set_ylabel("crosstrack gain a (rad/m)")
        ax.set_title(f"design sweep at coverage {d['coverage']}")
        ax.legend(fontsize=7)
        names.append(_save(fig, out, "design.png"))

    tr = summary.get("trajectories")
    if tr:
        fig, ax = plt.subplots(figsize=(10, 5))
        colours = ["k", "g", "tab:red", "tab:purple"]
        for (name, r), c in zip(tr.items(), colours):
            ax.plot(r["py"], r["px"], color=c, label=f"{name}: true" + (" (leaves runway)" if r["leaves_runway"] else ""))
            ax.plot(r["py_hat"], r["px_hat"], color=c, ls="--", lw=0.8, label=f"{name}: perceived")
        ax.axhline(config.half_width, color="grey", lw=2)
        ax.axhline(-config.half_width, color="grey", lw=2)
        ax.set_xlabel("p_y downtrack (m)")
        ax.set_ylabel("p_x crosstrack (m)")
        ax.set_title("worst-case error: true (solid) and perceived (dashed) trajectories")
        ax.legend(fontsize=7, ncol=2)
        names.append(_save(fig, out, "trajectories.png"))
    sd = summary.get("state_dependent")
    if sd:
        names += _state_figures(plt, out, config, sd, sd_verifications or {}, samples, x0)
    return names


def _state_figures(plt, out, config, sd, verifications, samples, x0) -> list[str]:
    """The per-region bound against p_x beside the global box (with the samples' |e|), and the
    safe sets (V > 0 at t = 0) on the (p_x, theta) plane of every verification of the study."""
    names = []
    fig, ax = plt.subplots(1, 2, figsize=(12, 4))
    lo, hi = config.lo[0], config.hi[0]
    edges = [lo] + [e for e in sd["partition"]["edges_m"] if lo < e < hi] + [hi]
    boxes = np.asarray(sd["region_boxes"], float)
    k0 = int(np.searchsorted(np.asarray(sd["partition"]["edges_m"]), lo, side="right"))
    for j, (unit, scale) in enumerate((("m", 1.0), ("deg", DEG))):
        if samples is not None and samples.states is not None:
            ax[j].plot(samples.states[:, 0], np.abs(samples.errors[:, j]) / scale, ".", ms=1.5, color="0.6",
                       label="|e| of the samples")
        for i in range(len(edges) - 1):
            ax[j].plot(edges[i:i + 2], [boxes[k0 + i, j] / scale] * 2, color="tab:green", lw=2,
                       label="per-region bound" if i == 0 else None)
        ax[j].axhline(sd["global_box"][j] / scale, color="tab:red", ls="--", label="global box")
        ax[j].set_xlabel("true p_x (m)")
        ax[j].set_ylabel(("|e_px|" if j == 0 else "|e_theta|") + f" ({unit})")
        ax[j].legend(fontsize=7)
    d = sd["delta"]
    fig.suptitle(f"calibrated at alpha = {sd['alpha']}" + (" (split conformal)" if d is None else f", delta = {d}")
                 + f": {sd['error_source']}", fontsize=9)
    names.append(_save(fig, out, "state_bound.png"))

    fig, ax = plt.subplots(figsize=(7, 5))
    styles = {"global": ("tab:red", "-"), "state-dependent": ("tab:green", "-"),
              "global, sampled": ("tab:red", ":"), "state-dependent, sampled": ("tab:green", ":")}
    for label, ver in verifications.items():
        g = ver.grid
        V = np.asarray(ver.value.values[-1])
        if g.ndim == 3:
            V = V[:, 0, :]
        col, ls = styles.get(label, ("k", "-"))
        empty = bool(np.all(V <= 0))
        if not empty and np.any(V <= 0):
            ax.contour(g.axes[0], g.axes[-1] / DEG, V.T, levels=[0.0], colors=[col], linestyles=[ls])
        ax.plot([], [], color=col, ls=ls, label=label + (" (no safe state)" if empty else ""))
    for e in sd["partition"]["edges_m"]:
        if lo < e < hi:
            ax.axvline(e, color="0.7", lw=0.8)
    ax.plot(x0[0], x0[-1] / DEG, "r*", ms=12, label="x0")
    ax.set_xlabel("p_x (m)")
    ax.set_ylabel("theta (deg)")
    ax.set_title("safe sets (V > 0 inside the curves) at the same guarantee")
    ax.legend(fontsize=7, loc="upper right")
    names.append(_save(fig, out, "safe_sets.png"))
    return names


def _state_html(sd: dict) -> str:
    esc = _html.escape
    rows = ""
    for name in ("global", "state-dependent"):
        r = sd[name]
        best = r.get("design", {}).get("best")
        best_txt = "" if best is None else f"a = {best['a']:.4f}, b = {best['b']:.3f} (V(x0) {best['value_x0']:.3f})"
        sampled = r.get("sampled")
        sampled_txt = "" if sampled is None else f"{sampled['value_x0']:.4f}"
        rows += (f"<tr><td>{name}</td><td>{r['value_x0']:.4f}</td><td>{'safe' if r['safe'] else 'UNSAFE'}</td>"
                 f"<td>{100 * r['safe_fraction']:.1f}%</td><td>{r['budget']['scale']:.3f}</td>"
                 f"<td>{best_txt}</td><td>{sampled_txt}</td><td>{esc(r['answer'])}</td></tr>")
    regions = "".join(f"<li>{esc(json.dumps(reg['state_bounds']))}: n = {reg['n_samples']}, box "
                      f"({reg['box'][0]:.3f} m, {reg['box'][1]:.4f} rad), {esc(reg['source'])}: "
                      f"{esc(reg['statement'])}</li>" for reg in sd["region_guarantee"]["regions"])
    period = sd.get("controller_period_s")
    return (f"<h2>State-dependent bound</h2><p>Errors: {esc(sd['error_source'])}. Calibrated per region of p_x "
            f"(edges {sd['partition']['edges_m']} m) and globally at the same guarantee (alpha = {sd['alpha']}, "
            f"delta = {sd['delta']}). {esc(sd['region_guarantee']['statement'])}</p><ul>{regions}</ul>"
            f"<p>Global box ({sd['global_box'][0]:.3f} m, {sd['global_box'][1]:.4f} rad): "
            f"{esc(sd['global_guarantee']['statement'])}</p><p>{esc(sd['neighbourhood'])}.</p>"
            "<table><tr><th>bound</th><th>V(x0)</th><th>verdict</th><th>safe set</th><th>error budget</th>"
            f"<th>design best</th><th>V(x0) sampled{'' if period is None else f' at {period} s'}</th><th>label</th>"
            f"</tr>{rows}</table>")


def html(out: str, config, summary: dict) -> str:
    """Write ``out``/report.html for a summary (the verdict per bound, the largest safe
    coverage and scale, the design, the figures listed in ``summary["figures"]``); returns
    its file name."""
    esc = _html.escape
    rows = ""
    if "coverages" in summary:
        for c, b, v, s in zip(summary["coverages"], summary["bounds"], summary["value_x0"], summary["safe"]):
            rows += (f"<tr><td>{c}</td><td>{b[0]:.3f}</td><td>{b[1]:.4f} ({b[1] / DEG:.2f} deg)</td>"
                     f"<td>{v:.4f}</td><td>{'safe' if s else 'UNSAFE'}</td></tr>")
    else:
        for b, v, s in zip(summary["bounds"], summary["value_x0"], summary["safe"]):
            rows += (f"<tr><td>given</td><td>{b[0]:.3f}</td><td>{b[1]:.4f}</td><td>{v:.4f}</td>"
                     f"<td>{'safe' if s else 'UNSAFE'}</td></tr>")
    figs = "".join(f'<figure><img src="{esc(n)}" style="max-width:100%"><figcaption>{esc(n)}</figcaption></figure>'
                   for n in summary.get("figures", []))
    d = summary.get("design")
    design = ""
    if d:
        design = (f"<h2>Robust design</h2><p>V(x0) over {len(d['a'])} x {len(d['b'])} gains at coverage "
                  f"{d['coverage']} (bound {d['bound'][0]:.3f} m, {d['bound'][1]:.4f} rad), on a "
                  f"{d['grid'][0]}x{d['grid'][1]} grid. Safest: a = {d['best']['a']:.4f}, b = {d['best']['b']:.3f}, "
                  f"V(x0) = {d['best']['value_x0']:.3f} m{' (' + esc(d['best']['note']) + ')' if 'note' in d['best'] else ''}. "
                  f"Original (a = {d['original']['a']}, "
                  f"b = {d['original']['b']}): V(x0) = {d['original']['value_x0']:.3f} m.</p>")
        for name, r in summary.get("trajectories", {}).items():
            grid_note = "; it leaves the grid's state range" if r.get("leaves_grid") else ""
            design += (f"<p>{esc(name)} (a = {r['a']:.4f}, b = {r['b']:.3f}): V(x0) = {r['value_x0']:.3f}; worst-case "
                       f"rollout {'leaves the runway' if r['leaves_runway'] else 'stays on the runway'}{grid_note}.</p>")
    safe_limits = ""
    if "max_safe_coverage" in summary:
        safe_limits = f"<p>Largest safe coverage: <b>{summary['max_safe_coverage']}</b> "
        safe_limits += esc(summary.get("max_safe_coverage_note", "")) + " (the paper finds 0.9968 with its data).</p>"
    if "max_safe_scale" in summary:
        m = summary["max_safe_scale"]
        safe_limits += f"<p>Error budget: x0 stays safe up to {m['scale']:.4f} x the bound {m['along_bound']}.</p>"
    synthetic = "SYNTHETIC" in summary.get("error_source", "")
    warn = ("<p style='color:#a00'><b>The perception errors are synthetic</b> (a seeded TaxiNet-like generator "
            "calibrated to published TinyTaxiNet statistics); pass --errors FILE.csv for real data.</p>"
            if synthetic else "")
    t = summary["timings"]
    doc = f"""<!doctype html><html><head><meta charset="utf-8"><title>rovercore taxinet</title>
<style>body{{font-family:sans-serif;max-width:1000px;margin:auto}}td,th{{padding:2px 8px;border-bottom:1px solid #ddd}}</style>
</head><body><h1>Aircraft taxiing under perception error</h1>
<p>Controller u = tan(a p̂_x + b θ̂), a = {config.gains[0]}, b = {config.gains[1]}; v = {config.v} m/s; failure
|p_x| ≥ {config.half_width} m; x0 = {tuple(config.x0)}; horizon {config.horizon} s.</p>
<p><b>What is exact:</b> {esc(summary['answer'])}. Grid {summary['grid']['shape']} ({esc(summary['reduction'])}),
accuracy {esc(summary['accuracy'])} (WENO5 + TVD-RK3 for very_high), BRT mode.</p>
<p><b>Leaving the grid:</b> {esc(summary.get('outside', 'not recorded'))}.</p>
<p>Errors: {esc(summary.get('error_source', ''))}. Coverage definition: {esc(summary.get('coverage_definition', 'n/a'))}.</p>
{warn}
<table><tr><th>coverage</th><th>e_px (m)</th><th>e_theta (rad)</th><th>V(x0)</th><th>verdict</th></tr>{rows}</table>
{safe_limits}{design}{_state_html(summary["state_dependent"]) if summary.get("state_dependent") else ""}{figs}
<p>Timings (s): {esc(', '.join(f'{k} {v:.1f}' for k, v in t.items()))}</p></body></html>"""
    write_text(os.path.join(out, "report.html"), doc)
    return "report.html"
