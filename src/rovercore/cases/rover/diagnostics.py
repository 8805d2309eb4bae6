"""What the BRT states no falsifier reached are: does the solver's own model reach failure from them?

Where not, V is lower than the model it was computed from supports (``consistency``). Both
readings of the boxes between nodes: interpolated, and the hull of each cell's boxes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ... import falsify
from ...controllers import TabulatedController
from ...falsify import Falsification
from ...verification import Verification
from . import consistency
from .baselines import SliceFalsification
from .config import RoverConfig, RoverProblem

__all__ = ["SolverModel", "solver_model", "exact_range_summary"]

_BOXES = ("interpolated", "cell_hull")


def _gap(cfg: RoverConfig, brt: Verification, states, best: Falsification) -> dict:
    """``consistency.gap_attribution`` of ``brt`` on ``states`` with both readings of the boxes."""
    reach = {box: consistency.inclusion_reach(brt, states, dt=cfg.dt, box=box, progress=cfg.progress)
             for box in _BOXES}
    return consistency.gap_attribution(brt, best, reach["interpolated"], cell_hull_min_l=reach["cell_hull"])


def _solver_path(brt: Verification, which: str, states, best: Falsification, table: TabulatedController, error,
                 dt: float):
    """(summary, paths) of the solver's inclusion from the unfalsified BRT state of ``brt`` with
    the lowest V, both readings of the boxes, checked against the table's exact range (None when
    every BRT state of the slice was falsified)."""
    values = np.asarray(brt.at(states, 0.0, out_of_bounds="nan"))
    candidates = np.flatnonzero((values <= 0) & ~best.falsified)
    if not len(candidates):
        return None
    i = int(candidates[np.argmin(values[candidates])])
    paths = {box: consistency.inclusion_path(brt, states[i], controller=table, error=error, dt=dt, box=box)
             for box in ("cell_hull", "interpolated")}
    keys = ("min_l", "steps_to_min", "outside_steps", "max_excess")
    summary = {"x0": np.asarray(states[i], float).tolist(), "V": float(values[i]),
               "falsifiers_min_l": float(best.min_l[i]), "brt": which,
               **{box: {k: p[k] for k in keys} for box, p in paths.items()}}
    return summary, paths


def exact_range_summary(exact_brt: Verification, brt: Verification, states, best: Falsification) -> dict:
    """What the exact-range BRT (a diagnostic) says next to the reported ``brt`` on the slice's
    ``states`` (B, 3), given the best of the falsifiers per state."""
    report = falsify.soundness_report(exact_brt, best)
    v_reported = np.asarray(brt.at(states, 0.0, out_of_bounds="nan"))
    v_exact = np.asarray(exact_brt.at(states, 0.0, out_of_bounds="nan"))
    unknown = (v_reported <= 0) & ~best.falsified
    return {
        "volume": exact_brt.volume(0.0), "horizon": exact_brt.horizon,
        "control_set": "exact range of the table's interpolant over the box (not the answer: a diagnostic)",
        "slice_states_in_brt": int((v_exact <= 0).sum()),
        # reported-BRT states that no falsifier reached and the exact-range BRT leaves out
        "unfalsified_outside_it": int((unknown & (v_exact > 0)).sum()),
        "unfalsified": int(unknown.sum()),
        # falsified states the exact-range BRT misses (the reported one must miss none)
        "falsified_outside_it": report["falsified_outside_brt"],
        "falsified_outside_it_without_margin": report["falsified_outside_brt_without_margin"],
    }


@dataclass(frozen=True)
class SolverModel:
    """The solver-model diagnostic.

    Attributes:
        gap: ``consistency.gap_attribution`` of the reported BRT.
        exact_range: ``exact_range_summary`` plus its own "gap", or None without the exact-range BRT.
        path: the summary of one path of the model from the deepest unfalsified state, or None.
        paths: that path's ``consistency.inclusion_path`` per box reading, or None.
    """

    gap: dict
    exact_range: dict | None
    path: dict | None
    paths: dict | None

    def to_json(self) -> dict:
        """{"gap", "exact_range_brt", "solver_path"}."""
        return {"gap": self.gap, "exact_range_brt": self.exact_range, "solver_path": self.path}


def solver_model(cfg: RoverConfig, prob: RoverProblem, table: TabulatedController, brt: Verification,
                 falsifiers: SliceFalsification) -> SolverModel:
    """The gap attribution of the reported (and exact-range) BRT, and one path of the model from
    the deepest unfalsified state against what the table can really do at each of its states
    (on the exact-range BRT when there is one: its boxes are the table's range at the nodes, so
    what lies outside is the grid's resolution alone)."""
    states, best, exact_brt = falsifiers.states, falsifiers.best, falsifiers.exact_brt
    gap = _gap(cfg, brt, states, best)
    exact_range = None
    if exact_brt is not None:
        exact_gap = _gap(cfg, exact_brt, states, best)
        exact_range = {**exact_range_summary(exact_brt, brt, states, best), "gap": exact_gap}
    path = _solver_path(brt if exact_brt is None else exact_brt, "reported" if exact_brt is None else "exact_range",
                        states, best, table, prob.error, cfg.dt)
    return SolverModel(gap, exact_range, None if path is None else path[0], None if path is None else path[1])
