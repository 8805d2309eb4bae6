"""What every falsifier returns: ``Falsification`` (per-state lowest l, its signals and the
replay's verdict) and ``best_of`` (the per-state best of several runs)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..replay import REPLAY_MARGIN

__all__ = ["Falsification", "best_of"]


def _empty():
    return np.empty((0,))


@dataclass(frozen=True)
class Falsification:
    """Per-state results over B states.

    ``min_l`` (B,): the falsifier's own lowest l (float32 loop, l at piece ends);
    ``errors`` (B, K, n) and ``disturbances`` (B, K, k) achieving it (shape (0,) when not
    kept, or, for disturbances, when the dynamics has none); ``confirmed`` (B,) bool: the
    independent ``replay`` confirmed the witness (replay min l <= -(margin + its error
    estimate)); ``replay_min_l`` (B,): the replay's min l (NaN where no candidate was
    replayed); ``replay_margin``: the margin used. ``snapshots``: N -> min_l after N
    samples (Monte Carlo), ``snapshot_confirmed``: N -> confirmed after N samples.
    ``dt``: the pieces' length (s), or with ``controller_period`` (s; None: the continuous
    loop) the RK4 substep of the zero-order hold whose pieces are the periods. Built without
    ``confirmed``, nothing is falsified (no witness was confirmed).
    """

    states: np.ndarray
    min_l: np.ndarray
    errors: np.ndarray
    method: str
    snapshots: dict = field(default_factory=dict)
    dt: float = 0.01
    disturbances: np.ndarray = field(default_factory=_empty)
    confirmed: np.ndarray | None = None
    replay_min_l: np.ndarray | None = None
    replay_margin: float = REPLAY_MARGIN
    snapshot_confirmed: dict = field(default_factory=dict)
    controller_period: float | None = None

    def __post_init__(self):
        B = len(np.asarray(self.min_l))
        c = np.zeros(B, bool) if self.confirmed is None else np.asarray(self.confirmed, bool)
        r = np.full(B, np.nan) if self.replay_min_l is None else np.asarray(self.replay_min_l, float)
        if c.shape != (B,) or r.shape != (B,):
            raise ValueError(f"confirmed and replay_min_l must have shape ({B},), got {c.shape} and {r.shape}")
        object.__setattr__(self, "confirmed", c)
        object.__setattr__(self, "replay_min_l", r)

    @property
    def falsified(self) -> np.ndarray:
        """(B,) bool: min_l <= 0 and the replay confirmed it."""
        return (np.asarray(self.min_l) <= 0) & self.confirmed

    @property
    def candidates(self) -> np.ndarray:
        """(B,) bool: min_l <= 0 (the falsifier's own loop), confirmed or not."""
        return np.asarray(self.min_l) <= 0

    def falsified_at(self, samples: int) -> np.ndarray:
        """(B,) bool: falsified (and confirmed) within the first ``samples`` (a snapshot)."""
        return (np.asarray(self.snapshots[samples]) <= 0) & np.asarray(self.snapshot_confirmed[samples], bool)


def mode_label(state_dep: bool, period: float | None) -> str:
    """What a falsifier's method label adds for a state-dependent bound and the zero-order hold."""
    parts = (["errors inside ebar(x(t), t)"] if state_dep else []) + \
        ([f"zero-order hold, period {period:g} s"] if period is not None else [])
    return f" [{'; '.join(parts)}]" if parts else ""


def best_of(*runs: Falsification) -> Falsification:
    """Per state, a confirmed witness when a run has one (the lowest min_l among those), else
    the lowest min_l, with its signals and replay (every run must have kept its errors, or
    none; the same for disturbances)."""
    if not runs:
        raise ValueError("best_of needs at least one Falsification")
    for r in runs[1:]:
        if r.states.shape != runs[0].states.shape or not np.array_equal(r.states, runs[0].states):
            raise ValueError("best_of: the falsifications were run on different states")
        if r.controller_period != runs[0].controller_period:
            raise ValueError(f"best_of: the falsifications simulated different loops (controller_period "
                             f"{runs[0].controller_period} and {r.controller_period} s)")
    m = np.stack([r.min_l for r in runs]).astype(float)
    fals = np.stack([r.falsified for r in runs])
    m_eff = np.where(np.isnan(m), np.inf, m)
    # the first run wins ties
    pick = np.where(fals.any(0), np.argmin(np.where(fals, m_eff, np.inf), axis=0), np.argmin(m_eff, axis=0))
    B = len(pick)
    cols = np.arange(B)

    def stacked(name):
        arrs = [getattr(r, name) for r in runs]
        if all(a.ndim == 3 and a.shape[0] == B for a in arrs) and len({a.shape for a in arrs}) == 1:
            return np.stack(arrs)[pick, cols]
        return np.empty((0,))

    return Falsification(runs[0].states, np.stack([r.min_l for r in runs])[pick, cols], stacked("errors"),
                         " + ".join(dict.fromkeys(r.method for r in runs)), {}, runs[0].dt,
                         disturbances=stacked("disturbances"),
                         confirmed=np.stack([r.confirmed for r in runs])[pick, cols],
                         replay_min_l=np.stack([r.replay_min_l for r in runs])[pick, cols],
                         replay_margin=max(r.replay_margin for r in runs),
                         controller_period=runs[0].controller_period)
