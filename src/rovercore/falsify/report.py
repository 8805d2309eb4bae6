"""Compare a BRT with a falsifier on the same states: ``soundness_report``."""

from __future__ import annotations

import math

import numpy as np

from ..value import node_gradient
from .result import Falsification

__all__ = ["soundness_report"]


def soundness_report(verification, falsified: Falsification, *, t: float = 0.0, margin: float | None = None,
                     refinement=None) -> dict:
    """Compare a BRT with a falsifier on the same states.

    ``falsified_outside_brt``: states with a confirmed witness (``Falsification.falsified``:
    the replay confirmed it) whose V exceeds ``margin`` (must be 0: the BRT is sound up to
    the grid's numerical error); ``brt_not_falsified``: BRT states no confirmed witness was
    found for (what is unknown); ``candidates_not_confirmed``: min l <= 0 in the falsifier's
    loop but not confirmed by the replay (counted nowhere else). The default margin is
    local: one cell diagonal times |grad V| at each state (V's node gradient at time ``t``
    interpolated there: the value change across one cell, the order of the grid's numerical
    error); its largest value is reported.

    The falsifier must have simulated the loop the verification analysed: a
    ``Falsification.controller_period`` other than the verification's
    ``problem["controller_period"]`` (None: the continuous loop) is a ValueError (checked
    where the verification has its live problem; a loaded one is taken as given).

    ``refinement``: a ``rovercore.refine`` result of this verification: the count that must be 0
    is then ``falsified_in_safe`` (confirmed witnesses the refinement calls safe; also
    ``falsified_in_unresolved``), the three-valued verdict replacing the margin rule.
    """
    prob = getattr(verification, "problem", None) or {}
    if prob and prob.get("controller_period") != falsified.controller_period:
        raise ValueError(f"the falsifier simulated controller_period={falsified.controller_period} s, the verification "
                         f"controller_period={prob.get('controller_period')} s: a state unsafe in one loop need not "
                         "be in the other; rerun the falsifier with the verification's controller_period")
    v = np.asarray(verification.at(falsified.states, t, out_of_bounds="nan"))
    rule = "given" if margin is not None else "one cell diagonal x |grad V| at the state"
    if margin is None:
        vf = verification.value
        slice_ = np.asarray(vf._slice(t - verification.horizon))
        g = np.asarray(vf.grid.interpolate(node_gradient(vf.grid, slice_), falsified.states, out_of_bounds="nan"))
        margin = math.hypot(*vf.grid.spacing) * np.linalg.norm(g, axis=-1)
    margin = np.broadcast_to(np.asarray(margin, float), v.shape)
    # a NaN margin (no gradient there) is no margin: a NaN would compare as "not outside"
    margin = np.where(np.isfinite(margin), margin, 0.0)
    fals = falsified.falsified
    in_brt = v <= 0
    three = {}
    if refinement is not None:
        cls = np.asarray(refinement.classify(falsified.states))
        three = {"falsified_in_safe": int((fals & (cls == 1)).sum()),
                 "falsified_in_unresolved": int((fals & (cls == 0)).sum())}
    return {
        "states": int(len(v)),
        "falsified": int(fals.sum()),
        "candidates_not_confirmed": int((falsified.candidates & ~falsified.confirmed).sum()),
        "in_brt": int(in_brt.sum()),
        "falsified_outside_brt": int((fals & (v > margin)).sum()),
        # states off the value function's grid (V is NaN there): neither inside nor outside
        "falsified_off_grid": int((fals & ~np.isfinite(v)).sum()),
        "falsified_outside_brt_without_margin": int((fals & ~in_brt).sum()),
        "brt_not_falsified": int((in_brt & ~fals).sum()),
        "margin": float(np.max(margin)) if margin.size else 0.0,
        "margin_rule": rule,
        "replay_margin": float(falsified.replay_margin),
        "controller_period": falsified.controller_period,
        "method": falsified.method,
        **three,
    }
