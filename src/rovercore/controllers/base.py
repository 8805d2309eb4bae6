"""The controller protocol: what every controller u = pi(x_hat) provides.

Shared code (``control_set``, ``verify``, ``max_safe_scale``, rollouts, falsifiers,
``counterexample``) calls these methods and never asks a controller its type, so a new
kind of controller is one subclass. A subclass must give ``one`` (the law for one
estimate, traceable JAX) and ``describe`` (JSON for reports); everything else has a sound
default:

* ``range_bounds``: the interval inclusion of ``one`` over each error box (conservative),
  or, for a law declared ``monotone``, the corners of the box (exact);
* ``check``: evaluates ``one`` once on a state of the grid (with JAX's index checks) and
  compares its output count with the dynamics' controls;
* worst case for rollouts: the corners of the error box, plus a short projected-gradient
  search for a law not declared monotone.

Override ``range_bounds`` with a tighter sound method where the law's structure gives one
(tables: the touched cells or the interpolant's exact range; networks: CROWN over cells).
A controller declared monotone has its corners evaluated inside the HJ solve, so it must
also be a JAX pytree (e.g. a ``jax.tree_util.register_dataclass`` dataclass).
"""

from __future__ import annotations

import abc
import copy
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import checkify

from ..bounds.range import (RangeBounds, corner_node_bounds, corner_range_bounds, interval_node_bounds,
                            interval_range_bounds)
from ..grid import Grid

__all__ = ["Controller", "check_control_count", "check_at_state"]


def check_control_count(name: str, m: int, dynamics=None) -> int:
    """m, after refusing a controller ``name`` whose m outputs differ from the dynamics'
    controls (``dynamics.u_lo`` (m,)); no dynamics: m as it is."""
    if dynamics is not None:
        m_dyn = int(np.asarray(dynamics.u_lo).shape[0])
        if m != m_dyn:
            raise ValueError(f"the controller gives {m} control(s), the dynamics take {m_dyn} (G is (n, {m_dyn})); "
                             "match the controller's outputs to the dynamics' controls")
    return m


def check_at_state(controller, x, dynamics=None, where: str | None = None, holder: str = "the state") -> int:
    """The number of controls m of ``controller.one`` evaluated once at the state x (n,), with
    JAX's index checks (a read of a state component x lacks would be clamped silently
    otherwise), after comparing m with the dynamics' controls. ValueError naming the problem
    and the fix. ``where`` names the state in messages (default: "a state of n components"),
    ``holder`` what gives the state its components ("the grid", "the state")."""
    x = jnp.asarray(np.asarray(x, float), jnp.float32)
    n = int(x.shape[0])
    where = where or f"a state of {n} components"
    name = getattr(controller, "name", type(controller).__name__)
    one = lambda s: jnp.atleast_1d(controller.one(s))
    try:
        err, out = checkify.checkify(one, errors=checkify.index_checks)(x)
    except (TypeError, ValueError, IndexError) as exc:
        raise ValueError(f"the controller {name!r} fails on {where}: {exc}") from exc
    except Exception:  # a primitive checkify cannot instrument: the shape check alone
        err, out = None, jax.eval_shape(one, x)
    msg = None if err is None else err.get()
    if msg:
        raise ValueError(f"the controller {name!r} indexes outside an array on {where} ({msg.strip()}): does it "
                         f"read a state component {holder} lacks? Give {holder} every component it reads")
    if out.ndim != 1:
        raise ValueError(f"the controller {name!r} returns shape {out.shape}; give a scalar or (m,)")
    return check_control_count(name, int(out.shape[0]), dynamics)


class Controller(abc.ABC):
    """A fixed controller u = pi(x_hat): x_hat (n,) the perceived state, u (m,) (control units).

    Attributes (class defaults; subclasses may make them dataclass fields):
        name: a label for reports.
        monotone: True if the clamped law's range over any error box is attained at the
            box's corners (pi monotone, either direction, in each component of x_hat).
            verify() and control_set() check the claim by sampling the grid's error boxes
            and fall back to ``without_monotone()`` with a warning where it is refuted.
    """

    name: str = "controller"
    monotone: bool = False

    # ------------------------------------------------------------------ the law
    @abc.abstractmethod
    def one(self, xhat):
        """u at one estimate: xhat (n,) -> (m,) (traceable JAX)."""

    def __call__(self, xhat):
        """u for a batch of estimates (..., n) -> (..., m) (``one`` mapped over the batch)."""
        xhat = jnp.asarray(xhat)
        flat = xhat.reshape(-1, xhat.shape[-1])
        out = jax.vmap(lambda s: jnp.atleast_1d(self.one(s)))(flat)
        return out.reshape(xhat.shape[:-1] + out.shape[-1:])

    @abc.abstractmethod
    def describe(self) -> dict:
        """JSON-ready description for reports (type, name, sizes, ...)."""

    def fingerprint(self) -> dict:
        """What identifies the law (digests of its numbers; settings such as ``monotone`` or
        bound methods excluded): a stored control set is refused for another fingerprint.
        Default: the type's name and ``describe()``."""
        return {"type": type(self).__name__, "describe": self.describe()}

    # ------------------------------------------------------------- validation
    def check(self, grid: Grid, dynamics=None) -> int:
        """The number of controls m, after validating the controller against ``grid`` (n axes)
        and the dynamics' control count: ``one`` is evaluated once at the grid's centre with
        JAX's index checks (a read of a state component the grid lacks would be clamped
        silently otherwise). ValueError naming the problem and the fix."""
        x0 = 0.5 * (np.asarray(grid.lo, float) + np.asarray(grid.hi, float))
        return check_at_state(self, x0, dynamics, where=f"a state of the grid's {grid.ndim} components",
                              holder="the grid")

    # ------------------------------------------------------------ range bounds
    def range_bounds(self, grid: Grid, ebars, u_lo, u_hi, *, progress: bool = True,
                     parallel: dict | None = None) -> RangeBounds:
        """Sound bounds of clip(pi(x + e), u_lo, u_hi) over |e| <= ebar at every node of ``grid``.

        Args:
            grid: the state grid.
            ebars: (n_boxes, n) error half-widths (state units).
            u_lo, u_hi: (m,) actuator limits (may be infinite).
            progress, parallel: for methods that report progress or run tiles elsewhere
                (``rovercore.parallel``); unused by the default.

        Returns:
            RangeBounds with lo, hi (n_boxes, *grid.shape, m). Default: the corners of each
            box if the law is declared monotone (exact), else the interval inclusion of
            ``one`` (conservative).
        """
        if self.monotone:
            return corner_range_bounds(self.one, grid, ebars, u_lo, u_hi)
        return interval_range_bounds(self.one, grid, ebars, u_lo, u_hi)

    def node_range_bounds(self, grid: Grid, boxes, u_lo, u_hi, *, progress: bool = True,
                          parallel: dict | None = None) -> RangeBounds | None:
        """Sound bounds of clip(pi(x + e), u_lo, u_hi) over |e| <= each node's own box, or None.

        Args:
            grid: the state grid.
            boxes: (n_slices, *grid.shape, n) one error box per node and slice (state units),
                e.g. a state-dependent bound's node boxes (``bounds.state_sets.node_boxes``).
            u_lo, u_hi, progress, parallel: as for ``range_bounds``.

        Returns:
            RangeBounds (n_slices, *grid.shape, m), or None where the controller has no
            per-node method: ``control_set`` then rounds the boxes up to a few levels and calls
            ``range_bounds`` once per level box. Default: where ``range_bounds`` is this class's
            own, the corners of each node's box (declared monotone) or the interval inclusion
            of ``one`` over it; None where a subclass overrides ``range_bounds`` (its method is
            then used on the level boxes).
        """
        if type(self).range_bounds is not Controller.range_bounds:
            return None
        if self.monotone:
            return corner_node_bounds(self.one, grid, boxes, u_lo, u_hi)
        return interval_node_bounds(self.one, grid, boxes, u_lo, u_hi)

    def without_monotone(self) -> "Controller":
        """This controller with ``monotone`` False (used where sampling refutes the claim).
        Default: ``self`` when not monotone, else a shallow copy with the attribute set
        (frozen dataclasses included); override it where a copy needs more."""
        if not self.monotone:
            return self
        clone = copy.copy(self)
        object.__setattr__(clone, "monotone", False)
        return clone

    # ------------------------------------------------- worst case for rollouts
    @property
    def worst_case_search(self) -> bool:
        """Whether rollouts and falsifiers add a projected-gradient search inside the error box
        to its corners (default: unless declared monotone)."""
        return not self.monotone

    def worst_error_program(self, ebar_max, u_lo, u_hi) -> Callable | None:
        """A traceable ``(x (n,), eb (n,), c (m,)) -> e (n,)`` minimising c . clip(pi(x + e), u_lo,
        u_hi) over |e| <= eb (eb <= ebar_max (n,) componentwise) exactly, or None (default:
        then corners + search). Witnesses are replayed, so this affects strength, not soundness."""
        return None

    def extreme_errors(self, x, ebar, ebar_max) -> list:
        """Errors (each (n,), |e| <= ebar) to try besides the box's corners in the Python
        worst-case rollout at state x (n,); ``ebar_max`` (n,) the largest box of the rollout.
        Default: none."""
        return []

    @property
    def worst_case_label(self) -> str:
        """How rollouts and falsifiers pick the worst error, for method labels."""
        return "corners" + (" + gradient search" if self.worst_case_search else "")
