"""The comparison's typed result: BRT volumes per method and horizon, the checks on them, and
their JSON and text forms."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Mapping

import numpy as np

__all__ = ["SetComparisonResult", "PUBLISHED", "METHODS", "table_rows"]

PUBLISHED = {0.5: (27.4, 50.9), 1.0: (39.9, 94.9), 1.5: (58.1, 162.2), 2.0: (82.8, 260.9), 2.5: (115.3, 365.3)}
"""The paper's appendix table (Appendix A, "Comparison with Set-Based NNCS Verification"):
horizon T (s) -> (the paper's HJ BRT volume, NNV 2.0's), m^2 rad. Published, not recomputed."""

METHODS = ("falsified", "rovercore", "box_crown", "box_crown_ibp", "box_ibp", "immrax")
"""The compared methods, from the tightest (a lower bound on the true BRT) to the loosest."""

PUBLISHED_NOTE = "published in the paper (Appendix A), NOT recomputed here; NNV 2.0 is MATLAB"
OUTSIDE = ("exit: leaving the domain is not failure (the rover's problem, paper section 6.2 and Appendix A, and "
           "the set-based peers' problem); the HJ boundary is extrapolated, nothing outside the domain is modelled")
FALSIFIED_OUTSIDE_RULE = ("beyond_margin: falsified nodes with V > one cell diagonal x |grad V| (must be 0); "
                          "without_margin: falsified nodes the grid puts just outside the BRT")
IMMRAX_ANSWER = "conservative (set-based over-approximation)"
FALSIFIED_ANSWER = "proven unsafe (lower bound on the true BRT)"


def published() -> dict:
    """The published columns as JSON: the note, horizons T (s), the paper's HJ volumes and NNV's (m^2 rad)."""
    return {"note": PUBLISHED_NOTE, "T": sorted(PUBLISHED), "paper_hj": [PUBLISHED[T][0] for T in sorted(PUBLISHED)],
            "nnv": [PUBLISHED[T][1] for T in sorted(PUBLISHED)]}


@dataclass(frozen=True)
class SetComparisonResult:
    """What ``set_comparison.run`` computed. Volumes in m^2 rad (BRT node count x cell volume).

    Attributes:
        config: the ``SetComparisonConfig`` that was run.
        horizons: (H,) horizons T (s), increasing.
        volume: method (``METHODS``) -> (H,) BRT volumes.
        ratio_to_rovercore: method -> (H,) volume / rovercore's volume (nan where that is 0).
        ordering: "T" -> {"a<=b": whether a's volume is at most b's} for the expected nesting.
        falsified_outside_rovercore: "T" -> {"beyond_margin", "without_margin", "margin"}:
            falsified nodes outside the rovercore BRT beyond the grid's margin (must be 0),
            without it, and the margin (value units).
        rovercore_nodes_outside_box_crown: "T" -> rovercore BRT nodes outside box_crown's.
        falsifier: the falsifier's settings and how many candidate nodes it tried.
        grid: ``Grid.describe()``; cell_volume: m^2 rad per node.
        scheme: the HJ scheme, as text.
        answers: method -> its label (exact / conservative / proven unsafe) and control set.
        immrax: the set-based peer's partition, step and inclusions.
        nn_training: the imitation network's training report.
        cache: {"mpc_labels", "nn"} -> "hit" or "computed".
        timings: stage -> seconds.
        run_dir: the run directory written, or None.
        masks: method -> T -> bool BRT mask (grid.shape); not part of the JSON.
    """

    config: Any
    horizons: tuple[float, ...]
    volume: dict[str, list[float]]
    ratio_to_rovercore: dict[str, list[float]]
    ordering: dict[str, dict[str, bool]]
    falsified_outside_rovercore: dict[str, dict]
    rovercore_nodes_outside_box_crown: dict[str, int]
    falsifier: dict
    grid: dict
    cell_volume: float
    scheme: str
    answers: dict[str, str]
    immrax: dict
    nn_training: dict
    cache: dict[str, str]
    timings: dict[str, float]
    run_dir: str | None = None
    masks: Mapping[str, Mapping[float, np.ndarray]] = field(default_factory=dict, repr=False, compare=False)

    @property
    def obstacle_cylinder_volume(self) -> float:
        """The obstacle disc times the heading range (m^2 rad): the smallest any BRT can be."""
        return float(np.pi * self.config.obstacle[2] ** 2 * (self.config.hi[2] - self.config.lo[2]))

    def to_json(self) -> dict:
        """The summary (summary.json): plain JSON types, keys as listed in the attributes."""
        summary = {
            "T": list(self.horizons),
            "volume": self.volume,
            "ratio_to_rovercore": self.ratio_to_rovercore,
            "ordering": self.ordering,
            "falsified_outside_rovercore": self.falsified_outside_rovercore,
            # the control sets are nested, so the BRTs are up to the scheme's numerical error
            "rovercore_nodes_outside_box_crown": self.rovercore_nodes_outside_box_crown,
            "falsified_outside_rule": FALSIFIED_OUTSIDE_RULE,
            "falsifier": self.falsifier,
            "published": published(),
            "obstacle_cylinder_volume": self.obstacle_cylinder_volume,
            "grid": self.grid, "cell_volume": self.cell_volume, "accuracy": self.config.accuracy,
            "outside": OUTSIDE,
            "scheme": self.scheme,
            "answers": self.answers,
            "immrax": self.immrax,
            "nn_training": self.nn_training,
            "cache": self.cache,
            "config": asdict(self.config),
            "timings": self.timings,
        }
        if self.run_dir is not None:
            summary["run_dir"] = self.run_dir
        return summary

    def failing_orderings(self) -> dict[str, list[str]]:
        """"T" -> the expected orderings that fail at that horizon (only horizons with one)."""
        bad = {T: [k for k, v in o.items() if not v] for T, o in self.ordering.items()}
        return {T: v for T, v in bad.items() if v}

    def report_lines(self) -> list[str]:
        """The text report the CLI prints: the volume table, orderings, soundness check, timings."""
        bad = self.failing_orderings()
        beyond = {T: v["beyond_margin"] for T, v in self.falsified_outside_rovercore.items()}
        out = self.run_dir
        lines = [f"BRT volumes (m^2 rad), ratio to rovercore in brackets; grid {self.grid['shape']}, {self.scheme}",
                 *table_rows(self.to_json()),
                 "published columns: from the paper (Appendix A), not recomputed here",
                 "orderings: " + ("all hold" if not bad else f"failing {bad}"),
                 f"falsified nodes outside the rovercore BRT beyond the grid margin (must be 0): {beyond}",
                 "timings: " + ", ".join(f"{k} {v:.1f} s" for k, v in self.timings.items())]
        if out is not None:
            lines.append(f"results: {out}/summary.json, {out}/brts.nc, {out}/brt_boundaries.png, {out}/report.html")
        return lines


def table_rows(summary: Mapping) -> list[str]:
    """The volume table as text lines: a header, then one row per horizon with each method's
    volume (m^2 rad) and ratio to rovercore, and the published columns where the paper has them.
    ``summary`` is ``SetComparisonResult.to_json()`` (or a summary.json read back)."""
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
