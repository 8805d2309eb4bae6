"""Closed-loop simulation of the true and the perceived state under an error policy.

    x' = f0(x, t) + G(x, t) clip(pi(x + e_k)) + Gd(x, t) d_k,   t in [t_k, t_{k+1})

The loop verify() analyses and the falsifiers simulate (docs/concepts/closed_loop.md):
the horizon is cut into pieces of dt (default 0.01 s; the last ends at the horizon
exactly), e_k and d_k are held over a piece, |e_k| within the piece's admissible bound
(``dynamics.admissible_bounds``: ebar at every instant of the piece), and the control is
re-evaluated at every RK4 stage with the dynamics at the stages' forward times
(``dynamics.loop_step``, float32). Error policies:

* ``"worst"``: from the value function at the piece start: e* minimising grad V . G u over
  the error box (the active corner for monotone laws), and d* minimising grad V . Gd d;
* ``"random"``: e (and d) uniform in their boxes on every piece (seeded);
* ``"zero"``: perfect perception (d = 0 clipped into its box);
* a callable ``policy(t, x) -> e`` (user-given; d as for "zero").

Rollouts return times t_0 .. t_K (K+1,), x (K+1, n) at those times, and per piece x_hat
= x_k + e_k (K, n), u (K, m) the control at the piece start (u varies inside the piece),
e (K, n), d (K, k) (shape (0,) without Gd) and l (K+1,).

A state-dependent bound ebar(x, t) (``rovercore.state_error``): the policy picks the error
in the box ebar at the piece start and its direction is held at the size
``dynamics.held_error`` gives along the trajectory. ``controller_period`` Δ (s): the
sampled-data loop (the zero-order hold): pieces of Δ, u = clip(pi(x_k + e_k)) held over
each (``dynamics.zoh_step``, ceil(Δ / dt) RK4 substeps; u is then the applied control
exactly), e_k within the bound at the sampling instant, and l[k + 1] the minimum of l over
piece k's substep ends (a collision between samples counts).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field, replace
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .controllers.base import check_at_state
from .dynamics import (admissible_bounds, check_controller_period, held_error, loop_pieces, loop_step, piece_schedule,
                       sample_bounds, zoh_step)
from .perception import as_error, error_sup
from .programs import program
from .replay import REPLAY_MARGIN, replay

__all__ = ["Rollout", "rollout", "confirm", "counterexample", "worst_case_scan", "worst_error", "worst_disturbance",
           "saved_slice_indices", "corner_signs"]


@dataclass(frozen=True)
class Rollout:
    """A simulated trajectory (see module docstring for shapes); ``collided`` is min l <= 0.
    ``confirmed``/``replay_min_l``: the independent replay's verdict, where one was run
    (``counterexample``), else None / NaN. ``controller_period`` (s): the zero-order hold's
    period the trajectory was simulated with (None: the continuous loop)."""

    times: np.ndarray
    x: np.ndarray
    x_hat: np.ndarray
    u: np.ndarray
    e: np.ndarray
    l: np.ndarray
    policy: str
    d: np.ndarray = field(default_factory=lambda: np.empty((0,)))
    confirmed: bool | None = None
    replay_min_l: float = float("nan")
    controller_period: float | None = None

    @property
    def collided(self) -> bool:
        """True when min l <= 0 along the trajectory."""
        # nanmin: a trajectory that later leaves the domain (a table controller is undefined
        # there, l becomes NaN) still counts the collision it had before
        return bool(np.nanmin(self.l) <= 0) if np.any(np.isfinite(self.l)) else False

    @property
    def min_l(self) -> float:
        """The lowest l along the trajectory (NaN where none is finite)."""
        return float(np.nanmin(self.l)) if np.any(np.isfinite(self.l)) else float("nan")

    @property
    def left_domain(self) -> bool:
        """True when the state became non-finite (the controller's domain was left)."""
        return bool(np.any(~np.isfinite(self.x)))

    def to_dict(self) -> dict:
        """JSON-ready arrays (as lists) and verdicts."""
        return {k: np.asarray(getattr(self, k)).tolist() for k in ("times", "x", "x_hat", "u", "e", "d", "l")} | {
            "policy": self.policy, "collided": self.collided, "confirmed": self.confirmed,
            "replay_min_l": self.replay_min_l, "controller_period": self.controller_period}


def _policy_error(policy, t: float, xf, n: int) -> np.ndarray:
    """The error policy's e (n,) at forward time t (s) and the state xf, checked: n finite values."""
    e = np.asarray(policy(t, xf), float)
    if e.shape != (n,) or not np.all(np.isfinite(e)):
        raise ValueError(f"the error policy returned {e.tolist()} at t={t}; it must give {n} finite values")
    return e


def _admissible_error(e, ebar, t: float, h: float, which: str) -> np.ndarray:
    """e as float32, refused when it leaves the bound ``ebar`` (n,) of the piece [t, t + h] (s)."""
    e32 = np.asarray(e, np.float32)
    if np.any(np.abs(e32) > ebar):
        raise ValueError(f"the error {e32.tolist()} on the piece [{t}, {t + h}] s lies outside the bound {which}, "
                         f"{np.asarray(ebar).tolist()}")
    return e32


def saved_slice_indices(solver_times, ts, horizon: float) -> np.ndarray:
    """For forward times ts (s), the index of the saved slice at or after solver time
    s = t - horizon (time to go horizon - t): the value the worst-case policy uses."""
    st = np.asarray(solver_times, float)
    return np.asarray([int(np.argmin(np.where(st >= t - horizon - 1e-9, st - (t - horizon), np.inf)))
                       for t in np.asarray(ts, float)], np.int64)


def _zero_disturbance(dynamics):
    """d = 0 clipped into its box (k,), or None without Gd."""
    if dynamics.Gd is None:
        return None
    return jnp.clip(jnp.zeros_like(jnp.asarray(dynamics.d_lo, jnp.float32)), dynamics.d_lo, dynamics.d_hi)


def _rollout_jax(dynamics, controller, err, failure, x0, horizon, policy, verification, dt, seed, period=None):
    """The same simulation as a compiled lax.scan (worst-case corners [+ search], random or zero)."""
    x0 = jnp.asarray(x0, jnp.float32)
    n = x0.shape[0]
    state_dep = bool(getattr(err, "state_dependent", False))
    sched, sub = loop_pieces(horizon, dt, period)
    K = sched.K
    if state_dep:
        ebar = jnp.zeros((K, n), jnp.float32)  # unused: the bound is read along the trajectory
    else:
        ebar = jnp.asarray(admissible_bounds(err, sched, n) if period is None else sample_bounds(err, sched, n))
    ts, hs = jnp.asarray(sched.starts, jnp.float32), jnp.asarray(sched.lengths, jnp.float32)
    grid = None
    if policy == "worst":
        vf = verification.value
        grid = vf.grid
        grads = vf.gradients
        idx = jnp.asarray(saved_slice_indices(vf.times, sched.starts, verification.horizon), jnp.int32)
    else:
        grads = jnp.zeros((1,) + (1,) * n + (n,), jnp.float32)
        idx = jnp.zeros(K, jnp.int32)
    keys = jax.random.split(jax.random.PRNGKey(seed), K)
    search = controller.worst_case_search
    label = policy + (" (corners + gradient search)" if policy == "worst" and search else "")
    # one compiled program per (system, controller, failure, policy, grid): kept by identity
    # (``programs.program``) since it closes over the failure callable and a controller that
    # need not be a pytree
    if state_dep or period is not None:
        # as value_guided: the controller's exact worst case, where it has one, over boxes up to
        # the largest of the horizon (a state-dependent bound's global sup), so both agree
        ebar_max = (np.asarray(error_sup(err, 0.0, float(horizon), n), np.float32) if state_dep
                    else np.asarray(ebar).max(0))
        run = program("rollout_loop", (dynamics, controller, failure) + ((err,) if state_dep else ()),
                      (policy, grid, n, sub, state_dep, ebar_max.tobytes()),
                      lambda: worst_case_scan(dynamics, controller, failure, policy, grid, n, search,
                                              ebar_max=ebar_max, error=err if state_dep else None, substeps=sub))
        if policy == "worst" and controller.worst_error_program(ebar_max, dynamics.u_lo, dynamics.u_hi) is not None:
            label = f"worst ({controller.worst_case_label})"
    else:
        run = program("rollout", (dynamics, controller, failure), (policy, grid, n),
                      lambda: worst_case_scan(dynamics, controller, failure, policy, grid, n, search))
    xs, xh, us, es, ds, ls = run(x0, ebar, ts, hs, idx, keys, grads)
    X = np.concatenate([np.asarray(x0)[None], np.asarray(xs)], 0).astype(float)
    L = np.concatenate([[float(failure(x0))], np.asarray(ls)]).astype(float)
    D = np.asarray(ds, float) if dynamics.Gd is not None else np.empty((0,))
    return Rollout(sched.times, X, np.asarray(xh, float), np.asarray(us, float), np.asarray(es, float), L, label, D,
                   controller_period=period)


def worst_error(dynamics, pi, p, x, eb, signs, search: bool, t=0.0):
    """The error in the box |e| <= eb minimising p . G(x, t) pi(x + e) (traceable): the best
    corner, then for non-monotone laws (networks, tables) a short projected-gradient
    search inside the box from it, kept only if it improves. p: grad V at x (n,); t: the
    forward time (s)."""
    Gx = dynamics.G(x, t, *dynamics._args())
    cands = signs * eb
    score = lambda e: p @ Gx @ pi(x + e)
    e = cands[jnp.argmin(jax.vmap(score)(cands))]
    if search:
        g_score = jax.grad(score)
        # a loop, not 8 unrolled copies of the controller's gradient: unrolled, a table
        # interpolant inside a rollout scan is slow to compile
        e_s = jax.lax.fori_loop(0, 8, lambda _, v: jnp.clip(v - 0.25 * eb * jnp.sign(g_score(v)), -eb, eb), e)
        e = jnp.where(score(e_s) < score(e), e_s, e)
    return e


def worst_disturbance(dynamics, p, x, t=0.0):
    """The disturbance end of its box that moves V the way ``dynamics.disturbance`` says,
    given grad V = p at x and forward time t (s) (traceable); None without disturbance."""
    if dynamics.Gd is None:
        return None
    c = p @ dynamics.Gd(x, t, *dynamics._args())
    lo_d, hi_d = jnp.asarray(dynamics.d_lo), jnp.asarray(dynamics.d_hi)
    return jnp.where(c >= 0, lo_d, hi_d) if dynamics.disturbance == "min" else jnp.where(c >= 0, hi_d, lo_d)


def corner_signs(n: int):
    """The 2^n sign vectors (2^n, n) of a box's corners (itertools.product order)."""
    return jnp.asarray(np.array(list(itertools.product((-1.0, 1.0), repeat=n))), jnp.float32)


def worst_case_scan(dynamics, controller, failure, policy, grid, n, search, ebar_max=None, error=None,
                    substeps=None):
    """The compiled rollout ``run(x0 (n,), ebar (K, n), ts (K,), hs (K,), idx (K,), keys (K, 2),
    grads (n_saved, *grid.shape, n))`` -> per piece (x_{k+1}, x_k + e_k, u at the piece start,
    e_k, d_k, l(x_{k+1})), each stacked over the K pieces.

    policy: "worst" (from grad V: ``grads`` at slice ``idx[k]`` on ``grid``), "random" or
    "zero"; n: the state dimension; search: add the projected-gradient search to the corners.
    ``ebar_max`` (n,): where ``controller.worst_error_program(ebar_max, u_lo, u_hi)`` gives an
    exact minimiser over boxes up to ebar_max (tables: ``bounds.table.box_argmin``), the worst
    case uses it instead of corners + search.
    ``error``: a state-dependent bound; ``ebar`` is then ignored, the policy picks the error
    in the box ebar at the piece start (at (x_k, t_k) and, continuous, (x_k, t_{k+1})) and
    ``dynamics.held_error`` sizes its direction along the trajectory (``ebar_max`` must
    bound ebar everywhere). ``substeps``: the zero-order hold (``dynamics.zoh_step``, l the
    minimum over the substeps' ends); None: one ``loop_step`` per piece.
    """
    args = dynamics._args()
    u_lo, u_hi = jnp.asarray(dynamics.u_lo), jnp.asarray(dynamics.u_hi)
    pi = lambda xh: jnp.clip(controller.one(xh), u_lo, u_hi)
    signs = corner_signs(n)
    kd = 0 if dynamics.Gd is None else int(np.asarray(dynamics.d_lo).shape[0])
    # the state lives on the grid's state space: periodic components stay in [lo, hi), so a
    # controller that is not periodic in them sees x + e exactly as the control set bounded it
    wrap = grid.wrap if grid is not None and grid.periodic_dims else (lambda y: y)
    exact = None if ebar_max is None else controller.worst_error_program(ebar_max, u_lo, u_hi)

    @jax.jit
    def run(x0, ebar, ts, hs, idx, keys, grads):
        def step(x, inp):
            eb, t, h, k, key = inp
            d = _zero_disturbance(dynamics)
            if error is not None:
                eb = error.at(x, t) if substeps is not None else jnp.minimum(error.at(x, t), error.at(x, t + h))
            if policy == "worst":
                p = grid.interpolate(grads[k], x, out_of_bounds="nan")
                p = jnp.where(jnp.isfinite(p), p, 0.0)
                if exact is not None:
                    e = exact(x, eb, p @ dynamics.G(x, t, *args))
                else:
                    e = worst_error(dynamics, pi, p, x, eb, signs, search, t)
                if kd:
                    d = worst_disturbance(dynamics, p, x, t)
            elif policy == "random":
                ke, kdk = jax.random.split(key)
                e = jax.random.uniform(ke, (n,), minval=-1.0, maxval=1.0) * eb
                if kd:
                    lo, hi = jnp.asarray(dynamics.d_lo), jnp.asarray(dynamics.d_hi)
                    d = jnp.clip(lo + jax.random.uniform(kdk, (kd,)) * (hi - lo), lo, hi)
            else:
                e = jnp.zeros(n, jnp.float32)
            if error is not None:
                # the chosen direction, held at the size the bound allows along the trajectory
                w = jnp.clip(e / jnp.where(eb > 0, eb, 1.0), -1.0, 1.0)
                e = held_error(dynamics, pi, error, w, x, t, h, d, zoh=substeps is not None)
            if substeps is not None:
                x_new, l_new = zoh_step(dynamics, pi, x, t, h, e, d, substeps, failure)
                x_new = wrap(x_new)
            else:
                x_new = wrap(loop_step(dynamics, pi, x, t, h, e, d))
                l_new = failure(x_new)
            dd = d if kd else jnp.zeros((0,), jnp.float32)
            return x_new, (x_new, x + e, pi(x + e), e, dd, l_new)

        return jax.lax.scan(step, x0, (ebar, ts, hs, idx, keys))[1]

    return run


def rollout(dynamics, controller, error, failure: Callable, x0, horizon: float, *, policy="worst",
            verification=None, dt: float = 0.01, seed: int = 0, fast: bool = False,
            controller_period: float | None = None) -> Rollout:
    """Simulate from x0 for ``horizon`` s; see the module docstring for the policies.

    Where the controller gives errors beyond the corners (``controller.extreme_errors``:
    a table's exact extremes over the box) the worst case also tries them (a Python loop);
    ``fast=True`` uses the compiled corners + gradient search instead. Both step the
    loop with ``dynamics.loop_step``, as the falsifiers do.

    ``controller_period`` Δ (s; None: the continuous loop, or the verification's
    ``problem["controller_period"]`` when it has one): the zero-order-hold loop, ``dt``
    its RK4 substep. With Δ or a state-dependent bound the worst case is the compiled one
    (corners + search, or the controller's exact program; no extreme-error loop), and a
    callable policy's e_k must lie in the bound at the piece start (ebar(x_k, t_k), and
    for the continuous loop also ebar(x_k, t_{k+1})); whether it stays admissible along
    the piece is the replay's to check (``confirm``).
    """
    err = as_error(error)
    if controller_period is None and verification is not None:
        controller_period = (getattr(verification, "problem", None) or {}).get("controller_period")
    period = check_controller_period(controller_period)
    state_dep = bool(getattr(err, "state_dependent", False))
    if state_dep or period is not None:
        if policy == "worst" and verification is None:
            raise ValueError("policy='worst' needs the Verification whose value function defines it")
        if not callable(failure):
            raise ValueError("rollouts need the failure function l(x) as a callable (the grid array "
                             "cannot be evaluated along a trajectory)")
        check_at_state(controller, np.asarray(x0, float), dynamics)
        if isinstance(policy, str):
            if policy not in ("worst", "random", "zero"):
                raise ValueError(f"policy must be 'worst', 'random', 'zero' or a callable, got {policy!r}")
            return _rollout_jax(dynamics, controller, err, failure, x0, horizon, policy, verification, dt, seed,
                                period)
        return _rollout_user(dynamics, controller, err, failure, x0, horizon, policy, dt, period)
    if policy == "worst" and verification is None:
        raise ValueError("policy='worst' needs the Verification whose value function defines it")
    if not callable(failure):
        raise ValueError("rollouts need the failure function l(x) as a callable (the grid array "
                         "cannot be evaluated along a trajectory)")
    check_at_state(controller, np.asarray(x0, float), dynamics)  # a clear error before any shape error
    sched = piece_schedule(horizon, dt)
    x = jnp.asarray(x0, jnp.float32)
    n = x.shape[0]
    ebars = admissible_bounds(err, sched, n).astype(float)
    ebar_max = ebars.max(0)  # sizes one compiled extreme search for the whole rollout
    # the Python loop where the controller has errors beyond the corners to try
    extremes = policy == "worst" and not fast and bool(
        controller.extreme_errors(np.asarray(x, float), ebars[0], ebar_max))
    if isinstance(policy, str) and policy in ("worst", "random", "zero") and not extremes:
        return _rollout_jax(dynamics, controller, err, failure, x0, horizon, policy, verification, dt, seed)
    if isinstance(policy, str) and policy != "worst":
        raise ValueError(f"policy must be 'worst', 'random', 'zero' or a callable, got {policy!r}")
    pi = lambda xh: jnp.clip(controller.one(xh), dynamics.u_lo, dynamics.u_hi)
    grid = verification.value.grid if verification is not None else None
    wrap = grid.wrap if grid is not None and grid.periodic_dims else (lambda y: y)
    kd = 0 if dynamics.Gd is None else int(np.asarray(dynamics.d_lo).shape[0])
    # one compiled piece (the scan's loop_step): the same signal gives the same trajectory on every path
    step = jax.jit(lambda y, t, h, e, d: wrap(loop_step(dynamics, pi, y, t, h, e, d if kd else None)))
    pi_j = jax.jit(pi)
    G = jax.jit(lambda s, t: dynamics.G(s, t, *dynamics._args()))
    Gd = None if not kd else jax.jit(lambda s, t: dynamics.Gd(s, t, *dynamics._args()))
    grads = None
    if policy == "worst":
        vf = verification.value
        grads = vf.gradients
        # compiled once (eager, the corner interpolation would dominate the rollout), the slice
        # picked inside the program (indexed in Python, each step would copy a slice)
        grad_at = jax.jit(lambda g, i, y: vf.grid.interpolate(g[i], y, out_of_bounds="nan"))
        # per piece, the saved slice for the remaining horizon (solver time t - T, the one at or after it)
        slice_of = saved_slice_indices(vf.times, sched.starts, verification.horizon)
    d0 = np.zeros(0) if not kd else np.asarray(_zero_disturbance(dynamics), float)
    xs, xhs, us, es, ds, ls = [np.asarray(x, float)], [], [], [], [], [float(failure(x))]
    for k in range(sched.K):
        t, h = float(sched.starts[k]), float(sched.lengths[k])
        ebar = ebars[k]
        d = d0
        xf = np.asarray(x, float)
        if policy == "worst":
            p = np.asarray(grad_at(grads, int(slice_of[k]), x), float)
            if not np.all(np.isfinite(p)):
                p = np.zeros(n)  # outside the grid: no gradient information; hold e = 0
            Gx = np.asarray(G(x, t), float)
            best, e = np.inf, np.zeros(n)
            for cand in _candidate_errors(controller, xf, ebar, ebar_max):
                val = float(p @ Gx @ np.asarray(pi_j(jnp.asarray(xf + cand, jnp.float32))))
                if val < best - 1e-12:
                    best, e = val, cand
            if kd:
                c = p @ np.asarray(Gd(x, t), float)
                d_lo, d_hi = np.asarray(dynamics.d_lo, float), np.asarray(dynamics.d_hi, float)
                d = np.where(c >= 0, d_lo, d_hi) if dynamics.disturbance == "min" else np.where(c >= 0, d_hi, d_lo)
        else:
            e = _policy_error(policy, t, xf, n)
        e32 = _admissible_error(e, ebar, t, h, "admissible over the whole piece")
        u = np.asarray(pi_j(x + e32), float)
        if not np.all(np.isfinite(u)):
            raise ValueError(f"the controller returned {u.tolist()} at the estimate {(xf + e32).tolist()} "
                             f"(t = {t:.3f} s): the estimate left the table's domain; tabulate it on a larger grid")
        x = step(x, jnp.float32(t), jnp.float32(h), jnp.asarray(e32), jnp.asarray(d, jnp.float32))
        xhs.append(xf + e32)
        us.append(u)
        es.append(e32.astype(float))
        ds.append(np.asarray(d, float))
        xs.append(np.asarray(x, float))
        ls.append(float(failure(x)))
    return Rollout(sched.times, np.array(xs), np.array(xhs), np.array(us), np.array(es), np.array(ls),
                   policy if isinstance(policy, str) else "user", np.array(ds) if kd else np.empty((0,)))


def _rollout_user(dynamics, controller, err, failure, x0, horizon, policy, dt, period) -> Rollout:
    """``rollout`` of a callable policy(t, x) -> e with a state-dependent bound and/or the
    zero-order hold (``period`` s), one compiled piece per step."""
    state_dep = bool(getattr(err, "state_dependent", False))
    sched, sub = loop_pieces(horizon, dt, period)
    x = jnp.asarray(x0, jnp.float32)
    n = x.shape[0]
    kd = 0 if dynamics.Gd is None else int(np.asarray(dynamics.d_lo).shape[0])
    if not state_dep:
        ebars = (admissible_bounds(err, sched, n) if period is None else sample_bounds(err, sched, n)).astype(float)
    pi = lambda xh: jnp.clip(controller.one(xh), dynamics.u_lo, dynamics.u_hi)
    d0 = None if not kd else _zero_disturbance(dynamics)

    def piece(y, t, h, e):
        if sub is not None:
            return zoh_step(dynamics, pi, y, t, h, e, d0, sub, failure)
        y = loop_step(dynamics, pi, y, t, h, e, d0)
        return y, failure(y)

    step = jax.jit(piece)
    pi_j = jax.jit(pi)
    at = jax.jit(err.at) if state_dep else None
    xs, xhs, us, es, ls = [np.asarray(x, float)], [], [], [], [float(failure(x))]
    for k in range(sched.K):
        t, h = float(sched.starts[k]), float(sched.lengths[k])
        xf = np.asarray(x, float)
        if state_dep:
            ebar = np.asarray(at(x, jnp.float32(t)), float)
            if period is None:
                ebar = np.minimum(ebar, np.asarray(at(x, jnp.float32(t + h)), float))
        else:
            ebar = ebars[k]
        e32 = _admissible_error(_policy_error(policy, t, xf, n), ebar, t, h, "at the piece's start")
        u = np.asarray(pi_j(x + e32), float)
        x, lx = step(x, jnp.float32(t), jnp.float32(h), jnp.asarray(e32))
        xhs.append(xf + e32)
        us.append(u)
        es.append(e32.astype(float))
        xs.append(np.asarray(x, float))
        ls.append(float(lx))
    D = np.broadcast_to(np.asarray(d0, float), (sched.K, kd)).copy() if kd else np.empty((0,))
    return Rollout(sched.times, np.array(xs), np.array(xhs), np.array(us), np.array(es), np.array(ls), "user", D,
                   controller_period=period)


def _candidate_errors(controller, x, ebar, ebar_max):
    """Errors to try for the worst case: the box corners, then the controller's own
    (``controller.extreme_errors``: for tables the points of the box where each control
    component of the interpolant is smallest and largest); ``ebar_max``: the rollout's
    largest box."""
    n = len(x)
    cands = [np.asarray(sg) * ebar for sg in itertools.product((-1.0, 1.0), repeat=n)]
    return cands + [np.asarray(e, float) for e in controller.extreme_errors(x, ebar, ebar_max)]


def counterexample(verification, x0, dt: float = 0.01, *, dynamics=None, controller=None, error=None,
                   failure=None, margin: float | None = None, controller_period: float | None = None):
    """The worst-case rollout from x0 if it enters the failure set and the independent
    replay (``replay.replay``) confirms it, else None. The returned rollout carries the
    replay's verdict (``confirmed``, ``replay_min_l``). ``controller_period`` (s): the
    zero-order hold, default the verification's ``problem["controller_period"]``.

    A verification loaded from disk (``rovercore.load``) has no live problem: pass it back
    as ``dynamics=``, ``controller=``, ``error=``, ``failure=`` (the ones it was computed
    with; given ones override the live problem's)."""
    given = {"dynamics": dynamics, "controller": controller, "error": error, "failure": failure}
    prob = {**(verification.problem or {}), **{k: v for k, v in given.items() if v is not None}}
    missing = [k for k in given if prob.get(k) is None]
    if missing:
        raise ValueError(f"counterexample needs the problem's {', '.join(missing)}: this Verification has no live "
                         "problem (it was loaded from disk); pass them, e.g. counterexample(ver, x0, dynamics=dyn, "
                         "controller=ctrl, error=err, failure=l), or rerun verify()")
    r = rollout(prob["dynamics"], prob["controller"], prob["error"], prob["failure"], x0,
                verification.horizon, policy="worst", verification=verification, dt=dt,
                controller_period=controller_period if controller_period is not None else
                prob.get("controller_period"))
    if not r.collided:
        return None
    r = confirm(r, prob["dynamics"], prob["controller"], prob["error"], prob["failure"], dt=dt, margin=margin)
    return r if r.confirmed else None


def confirm(r: Rollout, dynamics, controller, error, failure, *, dt: float, margin: float | None = None) -> Rollout:
    """``r`` with the independent replay's verdict (``replay.replay`` of its e and d from
    its x0 over its horizon, in its loop: ``r.controller_period``): ``confirmed`` (min l <=
    -(margin + estimate), every piece admissible) and ``replay_min_l``. A rollout that does
    not collide is replayed too."""
    rep = replay(dynamics, controller, error, failure, np.asarray(r.x[0])[None], np.asarray(r.e)[None],
                 dt=dt, horizon=float(r.times[-1]), disturbances=r.d[None] if r.d.size else None,
                 margin=REPLAY_MARGIN if margin is None else margin, controller_period=r.controller_period)
    return replace(r, confirmed=bool(rep.confirmed[0]), replay_min_l=float(rep.min_l[0]))
