"""The falsifiers' closed loop, one float32 ``dynamics.loop_step`` per piece (or, with a
``controller_period``, one ``dynamics.zoh_step``: the held control over RK4 substeps):
``simulate`` (min l of one state under given signals, traceable) and ``trajectories``
(batched states). ``piece_step`` is the step that draws the error inside a state-dependent
bound along the trajectory (``dynamics.held_error``)."""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ..dynamics import (PieceSchedule, check_controller_period, disturbance_count, held_error, loop_pieces, loop_step,
                        piece_schedule, zero_disturbance, zoh_step)
from ..programs import program

__all__ = ["simulate", "trajectories", "piece_step"]


def clipped_control(dynamics, controller) -> Callable:
    """x_hat (n,) -> clip(pi(x_hat), u_lo, u_hi) (m,): the control the loop applies."""
    u_lo, u_hi = jnp.asarray(dynamics.u_lo), jnp.asarray(dynamics.u_hi)
    return lambda xh: jnp.clip(controller.one(xh), u_lo, u_hi)


def piece_arrays(horizon: float, dt: float, K: int | None = None) -> tuple[PieceSchedule, jax.Array, jax.Array]:
    """The schedule of [0, horizon] (s) at dt (s) and its starts and lengths as float32 arrays
    (K,); with ``K`` given, a ValueError unless the schedule has K pieces."""
    sched = piece_schedule(horizon, dt)
    if K is not None and sched.K != K:
        raise ValueError(f"the signal has {K} pieces; a horizon of {horizon} s at dt = {dt} s has {sched.K}")
    return sched, jnp.asarray(sched.starts, jnp.float32), jnp.asarray(sched.lengths, jnp.float32)


def loop_arrays(horizon: float, dt: float, controller_period=None, K: int | None = None):
    """``piece_arrays`` of the loop's pieces (``dynamics.loop_pieces``) and its substeps per
    piece (None: continuous, one ``loop_step`` per piece)."""
    if controller_period is None:
        return piece_arrays(horizon, dt, K) + (None,)
    sched, sub = loop_pieces(horizon, dt, controller_period)
    if K is not None and sched.K != K:
        raise ValueError(f"the signal has {K} pieces; a horizon of {horizon} s at a controller period of "
                         f"{controller_period} s has {sched.K}")
    return sched, jnp.asarray(sched.starts, jnp.float32), jnp.asarray(sched.lengths, jnp.float32), sub


def piece_step(dynamics, pi, failure, substeps: int | None, error=None) -> Callable:
    """One piece of the falsifiers' loop: ``step(x, t, h, e, d) -> (x(t + h), l)``, or with a
    state-dependent ``error``, ``step(x, t, h, w, d)`` with the error w * b drawn by
    ``dynamics.held_error`` from the direction w (n,) in [-1, 1]^n -> (x(t + h), l, e).
    ``substeps`` None: ``loop_step`` and l at the piece's end; else the zero-order hold
    (``zoh_step``) and l the minimum over its substeps' ends. Traceable; ``d`` None without Gd."""
    zoh = substeps is not None

    def advance(x, t, h, e, d):
        if zoh:
            return zoh_step(dynamics, pi, x, t, h, e, d, substeps, failure)
        x = loop_step(dynamics, pi, x, t, h, e, d)
        return x, failure(x)

    if error is None:
        return advance

    def step(x, t, h, w, d):
        e = held_error(dynamics, pi, error, w, x, t, h, d, zoh=zoh)
        x, lx = advance(x, t, h, e, d)
        return x, lx, e

    return step


def simulate(dynamics, controller, failure, x0, errors, dt: float, disturbances=None, horizon: float | None = None,
             controller_period: float | None = None):
    """(min l, l at t_1 .. t_K (K,)) of the loop from one state x0 (n,) under the error signal
    ``errors`` (K, n) and, where the dynamics has Gd, ``disturbances`` (K, k) (None: d = 0
    clipped into its box). The pieces are those of ``horizon`` (s, default K dt) at dt (s):
    one ``loop_step`` each. With ``controller_period`` Δ (s): pieces of Δ (default horizon
    K Δ), the zero-order hold of ``dynamics.zoh_step`` with ceil(Δ / dt) substeps each, and
    the l of a piece the minimum over its substeps' ends. Traceable; float32."""
    K = errors.shape[0]
    period = check_controller_period(controller_period)
    T = K * float(dt if period is None else period) if horizon is None else float(horizon)
    if period is not None:
        _, ts, hs, sub = loop_arrays(T, dt, period, K)
        return _simulate_pieces(dynamics, controller, failure, x0, errors, disturbances, ts, hs, sub)
    _, ts, hs = piece_arrays(T, dt, K)
    pi = clipped_control(dynamics, controller)
    kd = disturbance_count(dynamics)
    if kd and disturbances is None:
        disturbances = jnp.broadcast_to(zero_disturbance(dynamics), (K, kd))
    ds = disturbances if kd else jnp.zeros((K, 0), jnp.float32)

    def body(carry, inp):
        x, m = carry
        e, d, t, h = inp
        x = loop_step(dynamics, pi, x, t, h, e, d if kd else None)
        lx = failure(x)
        # fmin: a rollout that leaves the controller's domain (NaN from there on) keeps
        # the collision it may have had before
        return (x, jnp.fmin(m, lx)), lx

    (_, m), ls = jax.lax.scan(body, (x0, failure(x0)), (errors, ds, ts, hs))
    return m, ls


def _simulate_pieces(dynamics, controller, failure, x0, errors, disturbances, ts, hs, substeps):
    """``simulate``'s loop over the given pieces with ``piece_step`` (the zero-order hold)."""
    K = errors.shape[0]
    pi = clipped_control(dynamics, controller)
    kd = disturbance_count(dynamics)
    if kd and disturbances is None:
        disturbances = jnp.broadcast_to(zero_disturbance(dynamics), (K, kd))
    ds = disturbances if kd else jnp.zeros((K, 0), jnp.float32)
    step = piece_step(dynamics, pi, failure, substeps)

    def body(carry, inp):
        x, m = carry
        e, d, t, h = inp
        x, lx = step(x, t, h, e, d if kd else None)
        return (x, jnp.fmin(m, lx)), lx

    (_, m), ls = jax.lax.scan(body, (x0, failure(x0)), (errors, ds, ts, hs))
    return m, ls


def trajectories(dynamics, controller, x0s, duration: float, dt: float, errors=None, disturbances=None,
                 controller_period: float | None = None):
    """Closed-loop states (B, K + 1, n) at t_0 .. t_K from starts x0s (B, n) over the K
    pieces of ``duration`` (s) at dt (s), with perfect estimation or the error signals
    ``errors`` (B, K, n) (and ``disturbances`` (B, K, k)); the loop of ``simulate``.
    With ``controller_period`` (s) the pieces are the controller's periods (the zero-order
    hold, ``simulate``) and the states are those at the samples. Batched, compiled."""
    x0s = jnp.asarray(x0s, jnp.float32)
    if x0s.ndim != 2:
        raise ValueError(f"x0s must be (B, n), got {x0s.shape}")
    if duration <= 0 or dt <= 0:
        raise ValueError(f"duration and dt must be > 0, got {duration} and {dt}")
    period = check_controller_period(controller_period)
    sched, ts, hs, sub = loop_arrays(duration, dt, period)
    K = sched.K
    B, n = x0s.shape
    kd = disturbance_count(dynamics)
    if errors is None:
        errors = jnp.zeros((B, K, n), jnp.float32)
    errors = jnp.asarray(errors, jnp.float32)
    if errors.shape != (B, K, n):
        raise ValueError(f"errors must be (B, K, n) = {(B, K, n)}, got {errors.shape}")
    if disturbances is None:
        disturbances = jnp.broadcast_to(zero_disturbance(dynamics), (B, K, kd)) if kd else \
            jnp.zeros((B, K, 0), jnp.float32)
    disturbances = jnp.asarray(disturbances, jnp.float32)
    if disturbances.shape != (B, K, kd):
        raise ValueError(f"disturbances must be (B, K, k) = {(B, K, kd)}, got {disturbances.shape}")

    def rollouts(ctrl, x0s, errors, ds):
        pi = clipped_control(dynamics, ctrl)

        def one(x0, es, dd):
            def body(x, inp):
                e, d, t, h = inp
                if sub is None:
                    x = loop_step(dynamics, pi, x, t, h, e, d if kd else None)
                else:
                    x = zoh_step(dynamics, pi, x, t, h, e, d if kd else None, sub)
                return x, x

            return jnp.concatenate([x0[None], jax.lax.scan(body, x0, (es, dd, ts, hs))[1]], 0)

        return jax.vmap(one)(x0s, errors, ds)

    leaves, treedef = jax.tree_util.tree_flatten(controller)
    settings = (K, float(dt), float(duration)) + (() if period is None else (period,))
    if len(leaves) == 1 and leaves[0] is controller:  # not a pytree: a constant of the program
        run = program("trajectories", (dynamics, controller), settings,
                      lambda: jax.jit(lambda x, e, d: rollouts(controller, x, e, d)))
        return np.asarray(run(x0s, errors, disturbances))
    # a pytree controller (an MLP, a table) is an argument: new weights (DAgger's rounds) reuse the program
    run = program("trajectories", (dynamics,), settings + (treedef,), lambda: jax.jit(rollouts))
    return np.asarray(run(controller, x0s, errors, disturbances))
