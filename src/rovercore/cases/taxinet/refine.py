"""The taxiing study's three-valued verdicts (``rovercore.refine``; ``rovercore taxinet --refine``).

Each verification of the study (one per coverage, or the given bound) is solved again on finer
grids, its nodes on (p_x, theta) classified safe / unsafe / unresolved, and x0 gets the class
too: the largest coverage at which x0 is *safe* by refinement is the three-valued answer to the
study's question. The study's own files stay as ``case.run`` writes them; this stage adds
``refinement_<label>.npz`` / ``.json``, ``refinement.png``, ``refinement.html`` and a
"refinement" entry in ``summary.json``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, replace

from ..._util import write_json, write_text
from ...refinement import CLASSES, refine
from ..refinement_report import classes_table, figure_classes, lines
from .case import TaxiNetConfig, error_box, failure_fn, problem
from .case import run as run_study
from .result import TaxiNetResult

__all__ = ["RefinedTaxiNet", "refine_study", "run"]


@dataclass(frozen=True)
class RefinedTaxiNet:
    """A taxiing study and its refinement.

    Attributes:
        study: the ``TaxiNetResult`` of ``case.run``.
        refinement: {"factors", "band", "runs": {label: Refinement.to_json() + "x0_class"},
            "largest_safe_coverage"}; labels as in ``study.verifications``.
        refinements: {label: Refinement} (not in the JSON).
    """

    study: TaxiNetResult
    refinement: dict
    refinements: dict

    def to_json(self) -> dict:
        """The study's summary with a "refinement" entry."""
        return {**self.study.to_json(), "refinement": self.refinement}

    def report_lines(self) -> list[str]:
        """The study's lines, then each refinement's and x0's class."""
        out = list(self.study.report_lines())
        for label, rec in self.refinement["runs"].items():
            name = f"coverage {label}" if label != "bound" else "given bound"
            out.extend(lines(name, rec))
            out.append(f"  x0: {rec['x0_class']} (V(x0) = {rec['x0_values'][0]:+.4f} on the study's grid)")
        if any(label != "bound" for label in self.refinement["runs"]):
            best = self.refinement["largest_safe_coverage"]
            out.append(f"largest listed coverage with x0 safe by refinement: {best}")
        return out


def _with_problem(config: TaxiNetConfig, bound, ver):
    """The verification with its problem record (a sweep's units send back arrays only)."""
    if ver.problem:
        return ver
    dyn, ctrl, grid, _, _ = problem(config)
    return replace(ver, problem={"dynamics": dyn, "controller": ctrl, "error": error_box(config, grid.ndim, bound),
                                 "failure": failure_fn(config), "accuracy": config.accuracy})


def refine_study(study: TaxiNetResult, factors, band: bool = False, out: str | None = None) -> RefinedTaxiNet:
    """Refine every verification of ``study`` by ``factors`` (``refine``); with ``out`` (the
    study's run directory) write the files named in the module docstring."""
    config = study.config
    _, _, _, _, x0 = problem(config)
    labels = list(study.verifications)
    runs, refinements = {}, {}
    for label, bound in zip(labels, study.bounds):
        ver = _with_problem(config, bound, study.verifications[label])
        r = refine(ver, factors, band=band, progress=config.progress)
        refinements[label] = r
        cls = int(r.classify(x0[None])[0])
        x0_vals = [float(v) for v in r.values_at(x0)[0]]
        runs[str(label)] = {**r.to_json(), "x0_class": CLASSES[cls], "x0_values": x0_vals, "bound": list(bound)}
    safe_covs = [c for c in labels if c != "bound" and runs[str(c)]["x0_class"] == "safe"]
    rec = {"factors": list(refinements[labels[0]].factors) if labels else list(factors), "band": bool(band),
           "runs": runs, "largest_safe_coverage": max(safe_covs) if safe_covs else None,
           "rule": "x0 safe: V(x0) above its margin on every grid (docs/concepts/refinement.md)"}
    result = RefinedTaxiNet(study, rec, refinements)
    if out is not None:
        _write(out, result)
    return result


def _write(out: str, result: RefinedTaxiNet) -> None:
    os.makedirs(out, exist_ok=True)
    saved = {}
    for label, r in result.refinements.items():
        saved[str(label)] = os.path.basename(r.save(os.path.join(out, f"refinement_{label}")))
    labels = list(result.refinements)
    # the figure: the largest coverage with x0 safe by refinement, else the first verification
    best = result.refinement["largest_safe_coverage"]
    shown = best if best is not None else labels[0]
    x0 = problem(result.study.config)[4]

    def extra(ax):
        ax.plot(x0[0], x0[-1], "k*", ms=12, label="x0")

    r = result.refinements[shown]
    fig = figure_classes(out, "refinement.png", r, axes=(0, r.grid.ndim - 1), labels=("p_x (m)", "theta (rad)"),
                         title=f"taxiing, {'coverage ' + str(shown) if shown != 'bound' else 'given bound'}: "
                               "three-valued verdict by refinement", extra=extra)
    rows = {(f"coverage {k}" if k != "bound" else "given bound") + f" (x0: {v['x0_class']})": v
            for k, v in result.refinement["runs"].items()}
    section = ("<h2>Three-valued verdicts by refinement</h2>"
               f"<p>Grids refined by {result.refinement['factors']} "
               f"({'band' if result.refinement['band'] else 'global'}); largest listed coverage with x0 safe by "
               f"refinement: {result.refinement['largest_safe_coverage']}.</p>"
               + classes_table(rows, "m rad") + f"<p><img src='{os.path.basename(fig)}' style='max-width:100%'></p>")
    write_text(os.path.join(out, "refinement.html"),
               "<!doctype html><html><head><meta charset='utf-8'><title>rovercore taxinet: refinement</title>"
               f"</head><body>{section}</body></html>")
    # the study's report gets the same section (written by case.run before this stage)
    report = os.path.join(out, "report.html")
    if os.path.isfile(report):
        with open(report) as fh:
            text = fh.read()
        if "</body>" in text:
            write_text(report, text.replace("</body>", section + "</body>", 1))
    result.refinement["saved"] = {**saved, "figure": os.path.basename(fig), "report": "refinement.html"}
    path = os.path.join(out, "summary.json")
    summary = {}
    if os.path.isfile(path):
        with open(path) as fh:
            summary = json.load(fh)
    summary["refinement"] = result.refinement
    write_json(path, summary)


def run(config: TaxiNetConfig = TaxiNetConfig(), out: str | None = None, *, factors=(1.5, 2.25),
        band: bool = False) -> RefinedTaxiNet:
    """``case.run(config, out)``, then ``refine_study`` of its verifications."""
    return refine_study(run_study(config, out=out), factors, band=band, out=out)
