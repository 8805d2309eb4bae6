"""The rover's mission rule: a run goes from its start to the goal; what happens after it is reported apart."""

from __future__ import annotations

import numpy as np

from ...perception import BoxError
from ...rollout import Rollout, rollout
from .config import GOAL, RoverConfig, failure

__all__ = ["first_index", "contacts", "goal_step", "perfect_estimation_mission"]


def first_index(mask) -> int | None:
    """Index of the first True of a 1-D mask, or None."""
    return int(np.argmax(mask)) if np.any(mask) else None


def contacts(l) -> np.ndarray:
    """l <= 0 elementwise, NaN (off the controller's domain) counting as no contact, as in
    ``Rollout.collided``."""
    l = np.asarray(l)
    return np.where(np.isfinite(l), l <= 0, False)


def goal_step(xs, goal, radius: float) -> int | None:
    """Index of the first state of xs (K, n) within ``radius`` (m) of ``goal`` in (p_x, p_y),
    or None: where a run reaches the goal."""
    xs = np.asarray(xs, float)
    return first_index(np.hypot(xs[:, 0] - goal[0], xs[:, 1] - goal[1]) <= radius)


def perfect_estimation_mission(dyn, ctrl, x0, duration: float,
                               cfg: RoverConfig) -> tuple[Rollout, int, bool, bool, bool]:
    """A zero-error rollout from x0 (n,) over ``duration`` s, split at its mission's end, the
    first state within the goal radius (else the whole run): (rollout, end, reached the goal,
    collided in the mission, collided after it); the mission is states 0 .. end - 1."""
    r = rollout(dyn, ctrl, BoxError([0.0, 0.0, 0.0]), failure, np.asarray(x0), duration, policy="zero", dt=cfg.dt)
    k_goal = goal_step(r.x, GOAL, cfg.goal_radius)
    end = len(r.x) if k_goal is None else k_goal + 1
    hit = contacts(r.l)
    return r, end, k_goal is not None, bool(hit[:end].any()), bool(hit[end:].any())
