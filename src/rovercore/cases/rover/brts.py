"""Control sets and BRTs: each controller's control set on the state-time grid and its BRT for every horizon."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ... import _util
from ...bounds.control_set import ControlSet, control_set, from_arrays, to_arrays
from ...controllers import TabulatedController
from ...verification import Verification, verify
from .. import cache
from .config import OUTSIDE, RoverConfig, RoverProblem, failure, parallel_options

__all__ = ["NN_BOUNDS", "controller_control_set", "horizon_brts", "ControllerBRTs", "exact_range_brt", "unstable"]

# the longest horizon keeps this many saved slices: the worst-case error policy needs V at every time to go
LONGEST_HORIZON_SLICES = 21
NN_BOUNDS = {"method": "cells", "bound": "crown"}
"""The network's bounds (``MLPController.with_bounds``): CROWN on every grid cell, then the window
over the error box."""


def controller_control_set(cfg: RoverConfig, prob: RoverProblem, name: str, controller, out: str | None, *,
                           cached: bool) -> tuple[ControlSet, bool]:
    """(control set of ``controller`` on ``prob.grid`` at ``prob.control_set_times``, cache hit).

    With ``cached`` (the network's, bounded with ``NN_BOUNDS``) the set is cached by a hash of
    the controller, those settings, the error, the grid and the times; else recomputed
    (the table's: cheap to recompute, against a large npz on the full grid, and its provenance
    refers to the table)."""
    def compute():
        return control_set(controller, prob.error, prob.grid, prob.control_set_times, dynamics=prob.dynamics,
                           progress=cfg.progress, parallel=parallel_options(cfg, out))

    if not cached:
        return compute(), False
    key = cache.key("rover-control-set", name, controller.fingerprint(), NN_BOUNDS, cfg.error_rate,
                    prob.grid.describe(), np.asarray(prob.control_set_times), [prob.dynamics.u_lo, prob.dynamics.u_hi])
    return cache.cached(cfg.cache_dir, f"control-set-{name}", key, compute,
                        lambda cs, path: _util.write_npz(path, to_arrays(cs)),
                        lambda path: from_arrays(np.load(path, allow_pickle=False)))


def horizon_brts(cfg: RoverConfig, prob: RoverProblem, controller, cs: ControlSet) -> dict[float, Verification]:
    """{T: the Verification of ``controller`` over horizon T} for every T of ``cfg.horizons``."""
    brts = {}
    for T in cfg.horizons:
        brts[T] = verify(prob.dynamics, controller, prob.error, prob.grid, failure, T, control_set=cs,
                         accuracy=cfg.accuracy, max_principle=cfg.max_principle, progress=cfg.progress,
                         saved_slices=LONGEST_HORIZON_SLICES if T == prob.horizon else 2, outside=OUTSIDE)
    return brts


def unstable(verification: Verification, **tag) -> list[dict]:
    """[tag + the solve's stability record] if verify() flagged the solve as blown up, else []."""
    record = verification.description.get("stability", {})
    return [] if record.get("stable", True) else [{**tag, **record}]


@dataclass(frozen=True)
class ControllerBRTs:
    """One controller's control set and BRTs.

    Attributes:
        name: "mpc" or "nn".
        control_set: its ControlSet on the state-time grid.
        verifications: {T (s): Verification}.
        cache_hit: the control set came from the cache.
    """

    name: str
    control_set: ControlSet
    verifications: dict
    cache_hit: bool

    def volumes(self) -> dict:
        """{"T.1f": BRT volume at t = 0 (m^2 rad)}."""
        return {f"{T:.1f}": v.volume(0.0) for T, v in self.verifications.items()}

    def unstable_solves(self) -> list[dict]:
        """The stability records of the solves verify() flagged as blown up."""
        return [u for T, v in self.verifications.items() for u in unstable(v, controller=self.name, horizon=T)]

    def to_json(self) -> dict:
        """{"brt_volume": ``volumes()``, "answer": the control set's method, "unstable_solves": [...]}."""
        return {"brt_volume": self.volumes(), "answer": self.control_set.method,
                "unstable_solves": self.unstable_solves()}


def exact_range_brt(cfg: RoverConfig, prob: RoverProblem, table: TabulatedController) -> Verification:
    """The longest horizon's BRT of the table with the exact range of its interpolant over the
    box as the control set (the touched cells reach up to a cell further): a sharper guide for
    the falsifier, and a diagnostic of how much of the reported BRT is grid-scale padding."""
    cs_exact = control_set(table.with_bounds(range="exact"), prob.error, prob.grid, prob.control_set_times,
                           dynamics=prob.dynamics, progress=cfg.progress)
    return verify(prob.dynamics, table, prob.error, prob.grid, failure, prob.horizon, control_set=cs_exact,
                  accuracy=cfg.accuracy, max_principle=cfg.max_principle, progress=cfg.progress,
                  saved_slices=LONGEST_HORIZON_SLICES, outside=OUTSIDE)
