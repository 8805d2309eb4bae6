"""Closed-loop simulation of the true and the perceived state under an error policy.

    x' = f0(x) + G(x) u + Gd(x) d,   u = clip(pi(x + e)),   |e| <= ebar(t)

A fixed step dt (default 0.01 s); e and d are held over each step (zero-order hold, as
a perception system updates its estimate). The step is the dynamics' exact flow when it
has one and no disturbance acts (the Dubins car: the same arc as ``falsify.simulate``,
so a rollout's collision is the one the falsifiers report), else RK4. Error policies:

* ``"worst"``: from the value function: e* minimising grad V . G u over the error box
  (the active corner for monotone laws), and d* minimising grad V . Gd d;
* ``"random"``: uniform in the box at every step (seeded);
* ``"zero"``: perfect perception;
* a callable ``policy(t, x) -> e`` (user-given).

Rollouts return times (K+1,), x (K+1, n), x_hat (K, n), u (K, m), e (K, n), l (K+1,).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .dynamics import rk4 as _rk4
from .errors import as_error
from .programs import program

__all__ = ["Rollout", "rollout", "counterexample"]


@dataclass(frozen=True)
class Rollout:
    """A simulated trajectory (see module docstring for shapes); ``collided`` is min l <= 0."""

    times: np.ndarray
    x: np.ndarray
    x_hat: np.ndarray
    u: np.ndarray
    e: np.ndarray
    l: np.ndarray
    policy: str

    @property
    def collided(self) -> bool:
        # nanmin: a trajectory that later leaves the domain (a table controller is undefined
        # there, l becomes NaN) still counts the collision it had before
        return bool(np.nanmin(self.l) <= 0) if np.any(np.isfinite(self.l)) else False

    @property
    def min_l(self) -> float:
        return float(np.nanmin(self.l)) if np.any(np.isfinite(self.l)) else float("nan")

    @property
    def left_domain(self) -> bool:
        return bool(np.any(~np.isfinite(self.x)))

    def to_dict(self) -> dict:
        return {k: np.asarray(getattr(self, k)).tolist() for k in ("times", "x", "x_hat", "u", "e", "l")} | {
            "policy": self.policy, "collided": self.collided}


def saved_slice_indices(solver_times, ts, horizon: float) -> np.ndarray:
    """For forward times ts (s), the index of the saved slice at or after solver time
    s = t - horizon (time to go horizon - t): the value the worst-case policy uses."""
    st = np.asarray(solver_times, float)
    return np.asarray([int(np.argmin(np.where(st >= t - horizon - 1e-9, st - (t - horizon), np.inf)))
                       for t in np.asarray(ts, float)], np.int64)


def _rollout_jax(dynamics, controller, err, failure, x0, horizon, policy, verification, dt, seed):
    """The same simulation as a compiled lax.scan (worst-case corners [+ search], random or zero)."""
    x0 = jnp.asarray(x0, jnp.float32)
    n = x0.shape[0]
    K = int(round(horizon / dt))
    ts = np.arange(K + 1) * dt
    ebar = jnp.asarray(np.stack([np.asarray(err(t), float) for t in ts[:-1]]), jnp.float32)  # (K, n)
    grid = None
    if policy == "worst":
        vf = verification.value
        grid = vf.grid
        grads = vf.gradients
        idx = jnp.asarray(saved_slice_indices(vf.times, ts[:-1], verification.horizon), jnp.int32)
    else:
        grads = jnp.zeros((1,) + (1,) * n + (n,), jnp.float32)
        idx = jnp.zeros(K, jnp.int32)
    keys = jax.random.split(jax.random.PRNGKey(seed), K)
    search = not getattr(controller, "monotone", False)
    # one compiled program per (system, controller, failure, policy, dt, grid)
    run = program("rollout", (dynamics, controller, failure), (policy, float(dt), grid, n),
                  lambda: _make_scan(dynamics, controller, failure, policy, dt, grid, n, search))
    xs, xh, us, es, ls = run(x0, ebar, idx, keys, grads)
    X = np.concatenate([np.asarray(x0)[None], np.asarray(xs)], 0).astype(float)
    L = np.concatenate([[float(failure(x0))], np.asarray(ls)]).astype(float)
    label = policy + (" (corners + gradient search)" if policy == "worst" and search else "")
    return Rollout(ts, X, np.asarray(xh, float), np.asarray(us, float), np.asarray(es, float), L, label)


def worst_error(dynamics, pi, p, x, eb, signs, search: bool):
    """The error in the box |e| <= eb minimising p . G(x) pi(x + e) (traceable): the best
    corner, then for non-monotone laws (networks, tables) a short projected-gradient
    search inside the box from it, kept only if it improves. p: grad V at x (n,)."""
    Gx = dynamics.G(x, 0.0, *dynamics._args())
    cands = signs * eb
    score = lambda e: p @ Gx @ pi(x + e)
    e = cands[jnp.argmin(jax.vmap(score)(cands))]
    if search:
        g_score = jax.grad(score)
        # a loop, not 8 unrolled copies of the controller's gradient: XLA took half a minute
        # to compile the unrolled table interpolant inside a rollout scan
        e_s = jax.lax.fori_loop(0, 8, lambda _, v: jnp.clip(v - 0.25 * eb * jnp.sign(g_score(v)), -eb, eb), e)
        e = jnp.where(score(e_s) < score(e), e_s, e)
    return e


def worst_disturbance(dynamics, p, x):
    """The disturbance end of its box that moves V the way ``dynamics.disturbance`` says,
    given grad V = p at x (traceable); None for a system without disturbance."""
    if dynamics.Gd is None:
        return None
    c = p @ dynamics.Gd(x, 0.0, *dynamics._args())
    lo_d, hi_d = jnp.asarray(dynamics.d_lo), jnp.asarray(dynamics.d_hi)
    return jnp.where(c >= 0, lo_d, hi_d) if dynamics.disturbance == "min" else jnp.where(c >= 0, hi_d, lo_d)


def corner_signs(n: int):
    return jnp.asarray(np.array(list(itertools.product((-1.0, 1.0), repeat=n))), jnp.float32)


def _make_scan(dynamics, controller, failure, policy, dt, grid, n, search, ebar_max=None):
    """The compiled rollout. ``ebar_max`` (n,): for a table controller, the worst case is the
    exact minimiser over the box's candidates (``bounds.table.box_argmin``, boxes up to
    ebar_max) instead of corners + search."""
    from .bounds import table as table_bounds
    from .controllers.tabulated import TabulatedController

    args = dynamics._args()
    u_lo, u_hi = jnp.asarray(dynamics.u_lo), jnp.asarray(dynamics.u_hi)
    pi = lambda xh: jnp.clip(controller.one(xh), u_lo, u_hi)
    signs = corner_signs(n)
    has_d = dynamics.Gd is not None and policy == "worst"
    # the state lives on the grid's state space: periodic components stay in [lo, hi), so a
    # controller that is not periodic in them sees x + e exactly as the control set bounded it
    wrap = grid.wrap if grid is not None and grid.periodic_dims else (lambda y: y)
    exact_table = ebar_max is not None and isinstance(controller, TabulatedController)
    if exact_table:
        widths = table_bounds.box_widths(controller.grid, ebar_max)
        table2 = table_bounds.padded_table(controller)

    @jax.jit
    def run(x0, ebar, idx, keys, grads):
        def step(x, inp):
            eb, k, key = inp
            d = None
            if policy == "worst":
                p = grid.interpolate(grads[k], x, out_of_bounds="nan")
                p = jnp.where(jnp.isfinite(p), p, 0.0)
                if exact_table:
                    c = p @ dynamics.G(x, 0.0, *args)
                    e = table_bounds.box_argmin(controller, table2, x, eb, c, widths, u_lo, u_hi)
                else:
                    e = worst_error(dynamics, pi, p, x, eb, signs, search)
                if has_d:
                    d = worst_disturbance(dynamics, p, x)
            elif policy == "random":
                e = jax.random.uniform(key, (n,), minval=-1.0, maxval=1.0) * eb
            else:
                e = jnp.zeros(n, jnp.float32)
            u = pi(x + e)
            x_new = wrap(dynamics.step(x, u, dt, d))
            return x_new, (x_new, x + e, u, e, failure(x_new))

        return jax.lax.scan(step, x0, (ebar, idx, keys))[1]

    return run


def rollout(dynamics, controller, error, failure: Callable, x0, horizon: float, *, policy="worst",
            verification=None, dt: float = 0.01, seed: int = 0, fast: bool = False) -> Rollout:
    """Simulate from x0 for ``horizon`` s; see the module docstring for the policies.

    For tables the worst case also tries the extreme table nodes (a Python loop);
    ``fast=True`` uses the compiled corners + gradient search instead.
    """
    from .controllers.tabulated import TabulatedController

    err = as_error(error)
    if policy == "worst" and verification is None:
        raise ValueError("policy='worst' needs the Verification whose value function defines it")
    if not callable(failure):
        raise ValueError("rollouts need the failure function l(x) as a callable (the grid array "
                         "cannot be evaluated along a trajectory)")
    if int(round(horizon / dt)) <= 0:
        raise ValueError(f"horizon ({horizon} s) must be at least one step dt = {dt} s")
    if isinstance(policy, str) and policy in ("worst", "random", "zero") and not (
            policy == "worst" and isinstance(controller, TabulatedController) and not fast):
        return _rollout_jax(dynamics, controller, err, failure, x0, horizon, policy, verification, dt, seed)
    x = np.asarray(x0, float).copy()
    n = x.size
    steps = int(round(horizon / dt))
    if steps <= 0:
        raise ValueError(f"horizon ({horizon} s) must be at least one step dt = {dt} s")
    rng = np.random.default_rng(seed)
    pi = jax.jit(lambda xh: jnp.clip(controller.one(xh), dynamics.u_lo, dynamics.u_hi))
    f0 = jax.jit(lambda s: dynamics.f0(s, 0.0, *dynamics._args()))
    G = jax.jit(lambda s: dynamics.G(s, 0.0, *dynamics._args()))
    Gd = None if dynamics.Gd is None else jax.jit(lambda s: dynamics.Gd(s, 0.0, *dynamics._args()))
    exact = None if dynamics.exact_step is None else jax.jit(lambda s, u: dynamics.step(s, u, dt))
    lf = failure if callable(failure) else None
    if lf is None:
        raise ValueError("rollouts need the failure function l(x) as a callable (the grid array "
                         "cannot be evaluated along a trajectory)")
    ts = np.arange(steps + 1) * dt
    ebars = np.stack([np.asarray(err(t), float) for t in ts[:-1]])
    grads = None
    if policy == "worst":
        if verification is None:
            raise ValueError("policy='worst' needs the Verification whose value function defines it")
        vf = verification.value
        grads = vf.gradients
        # compiled once: eager, the 8-corner interpolation was ~80 % of a 500-step rollout
        # the slice picked inside the program: indexed in Python, each step would copy a slice
        grad_at = jax.jit(lambda g, i, y: vf.grid.interpolate(g[i], y, out_of_bounds="nan"))
        # per step, the saved slice for the remaining horizon (solver time t - T, the one at or after it)
        slice_of = saved_slice_indices(vf.times, ts[:-1], verification.horizon)
    widths = None
    if policy == "worst" and isinstance(controller, TabulatedController):
        from .bounds.table import box_widths

        widths = box_widths(controller.grid, ebars.max(0))  # one compiled search for the whole rollout
    xs, xhs, us, es, ls = [x.copy()], [], [], [], [float(lf(jnp.asarray(x)))]
    for k in range(steps):
        t = ts[k]
        ebar = ebars[k]
        d = None
        if policy == "worst":
            p = np.asarray(grad_at(grads, int(slice_of[k]), jnp.asarray(x, jnp.float32)), float)
            if not np.all(np.isfinite(p)):
                p = np.zeros(n)  # outside the grid: no gradient information; hold e = 0
            Gx = np.asarray(G(jnp.asarray(x)))
            best, e = np.inf, np.zeros(n)
            for cand in _candidate_errors(controller, x, ebar, widths):
                val = float(p @ Gx @ np.asarray(pi(jnp.asarray(x + cand))))
                if val < best - 1e-12:
                    best, e = val, cand
            if Gd is not None:
                c = p @ np.asarray(Gd(jnp.asarray(x)))
                d_lo, d_hi = np.asarray(dynamics.d_lo, float), np.asarray(dynamics.d_hi, float)
                d = np.where(c >= 0, d_lo, d_hi) if dynamics.disturbance == "min" else np.where(c >= 0, d_hi, d_lo)
        elif policy == "random":
            e = rng.uniform(-1.0, 1.0, n) * ebar
        elif policy == "zero":
            e = np.zeros(n)
        elif callable(policy):
            e = np.asarray(policy(t, x), float)
            if np.any(np.abs(e) > ebar + 1e-9):
                raise ValueError(f"the error policy returned {e.tolist()} at t={t}, outside the bound "
                                 f"{ebar.tolist()}")
        else:
            raise ValueError(f"policy must be 'worst', 'random', 'zero' or a callable, got {policy!r}")
        x_hat = x + e
        u = np.asarray(pi(jnp.asarray(x_hat)), float)
        if not np.all(np.isfinite(u)):
            raise ValueError(f"the controller returned {u.tolist()} at the estimate {x_hat.tolist()} (t = {t:.3f} s): "
                             "the estimate left the table's domain; tabulate it on a larger grid")

        def f(s, u=u, d=d):
            out = np.asarray(f0(jnp.asarray(s))) + np.asarray(G(jnp.asarray(s))) @ u
            if d is not None:
                out = out + np.asarray(Gd(jnp.asarray(s))) @ d
            return out

        # the exact flow in float32, as in the compiled scan and falsify.simulate: the same
        # signal gives the same trajectory on every path
        x = np.asarray(exact(jnp.asarray(x, jnp.float32), jnp.asarray(u, jnp.float32)), float) \
            if exact is not None and d is None else _rk4(f, x, dt)
        xhs.append(x_hat)
        us.append(u)
        es.append(e)
        xs.append(x.copy())
        ls.append(float(lf(jnp.asarray(x))))
    return Rollout(ts, np.array(xs), np.array(xhs), np.array(us), np.array(es), np.array(ls),
                   policy if isinstance(policy, str) else "user")


def _candidate_errors(controller, x, ebar, widths=None):
    """Errors to try for the worst case: the box corners, and for tables the points of the
    box where each control component of the interpolant is smallest and largest (exact;
    ``widths``: the largest box's, see ``bounds.table.interpolant_extreme_error``)."""
    from .controllers.tabulated import TabulatedController

    n = len(x)
    cands = [np.asarray(sg) * ebar for sg in itertools.product((-1.0, 1.0), repeat=n)]
    if isinstance(controller, TabulatedController):
        from .bounds.table import interpolant_extreme_error

        cands += [interpolant_extreme_error(controller, x, ebar, j, which, widths)
                  for j in range(controller.m) for which in ("lo", "hi")]
    return cands


def counterexample(verification, x0, dt: float = 0.01):
    """The worst-case rollout from x0 if it really enters the failure set, else None."""
    prob = verification.problem
    if not prob:
        raise ValueError("this Verification was loaded from disk; counterexamples need the live problem "
                         "(dynamics, controller, failure function): rerun verify()")
    r = rollout(prob["dynamics"], prob["controller"], prob["error"], prob["failure"], x0,
                verification.horizon, policy="worst", verification=verification, dt=dt)
    return r if r.collided else None
