"""The rover's three-valued verdict (``rovercore.refine``): the reported MPC BRT (longest horizon)
solved again on finer grids, its nodes classified safe / unsafe / unresolved, and the slice's
falsified states counted by the class the grids give them (none may be "safe")."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...refinement import Refinement, refine
from ...verification import Verification
from ..refinement_report import figure_classes
from .config import GOAL, OBSTACLES, RoverConfig

__all__ = ["RoverRefinement", "refine_reported", "figure_refinement"]


@dataclass(frozen=True)
class RoverRefinement:
    """The refinement of the reported BRT.

    Attributes:
        refinement: the ``Refinement`` (classes on the run's grid at t = 0).
        horizon: the reported BRT's horizon (s).
        slice_classes: {"safe" | "unsafe" | "unresolved": states} of the theta = 0 slice's
            falsifier states, by the grids alone.
    """

    refinement: Refinement
    horizon: float
    slice_classes: dict

    def to_json(self) -> dict:
        """The refinement's record, its horizon and the slice's states per class."""
        return {**self.refinement.to_json(), "controller": "mpc", "horizon": self.horizon,
                "slice_states": self.slice_classes}


def refine_reported(cfg: RoverConfig, reported: Verification, slice_states: np.ndarray, falsified) -> RoverRefinement:
    """``refine(reported, cfg.refine, band=cfg.refine_band)`` with the slice's falsified states
    (``falsified``: the best of the falsifiers, a Falsification on ``slice_states``)."""
    r = refine(reported, cfg.refine, band=cfg.refine_band, falsified=falsified, progress=cfg.progress)
    cls = r.classify(slice_states)
    counts = {name: int((cls == code).sum()) for code, name in ((1, "safe"), (-1, "unsafe"), (0, "unresolved"))}
    return RoverRefinement(r, float(reported.horizon), counts)


def figure_refinement(out: str, rr: RoverRefinement) -> str:
    """The classes at theta = 0 with the obstacles and the falsified slice states."""
    r = rr.refinement

    def extra(ax):
        from matplotlib.patches import Circle  # deferred: matplotlib is heavy and only the figures need it

        for (cx, cy, rad) in OBSTACLES:
            ax.add_patch(Circle((cx, cy), rad, fill=False, color="k"))
        f = np.asarray(r.falsified)
        if len(f):
            ax.plot(f[:, 0], f[:, 1], "k.", ms=2, label="falsified (confirmed)")
        ax.plot(*GOAL, "*", color="gold", ms=12, mec="k")
        ax.set_aspect("equal")

    return figure_classes(out, "refinement.png", r, axes=(0, 1), fixed={2: 0.0}, labels=("p_x (m)", "p_y (m)"),
                          title=f"MPC, T = {rr.horizon:g} s, theta = 0: three-valued verdict by refinement",
                          extra=extra)
