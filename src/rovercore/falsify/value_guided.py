"""Value-guided falsification: the worst-case policy of the value function (``rollout``
policy "worst": e from the error box, d = ``rollout.worst_disturbance``) from many states
at once."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .._util import pad_indices, progress_bar
from ..controllers.base import check_at_state
from ..dynamics import admissible_bounds, check_controller_period, disturbance_count, sample_bounds
from ..perception import as_error, error_sup
from ..replay import REPLAY_MARGIN, check_replay_margin, confirm_candidates
from ..rollout import saved_slice_indices, worst_case_scan
from .result import Falsification, mode_label
from .simulate import loop_arrays, piece_arrays

__all__ = ["value_guided"]


def value_guided(dynamics, controller, error, failure, states, verification, horizon: float | None = None, *,
                 dt: float = 0.01, batch: int = 2048, search: bool | None = None, keep_errors: bool = False,
                 replay_margin: float = REPLAY_MARGIN, progress: bool = True,
                 controller_period: float | None = None) -> Falsification:
    """Roll out the value function's worst-case policy from each state of ``states`` (B, n)
    (batched).

    On piece k (forward time t_k, s) the error is the one the controller's worst case
    gives (``Controller.worst_error_program`` where it has an exact one, e.g. a table's
    extremes; else the corner of the piece's admissible box minimising grad V . G u, plus,
    with ``search`` (default ``Controller.worst_case_search``), a short projected-gradient
    search), and d = ``rollout.worst_disturbance``, with V at time to go ``horizon - t_k``;
    both held over the piece. ``horizon`` (s) may be shorter than the verification's only
    for a time-invariant error bound and dynamics (then V at a time to go does not depend on
    the horizon it came from). The signals (B, K, n) and (B, K, k) are kept only with
    ``keep_errors`` (they would not fit for whole BRTs; e.g. to seed
    ``adversarial(init_errors=)``); candidates are replayed batch by batch either way.
    ``rollout(..., policy="worst")`` from a state reproduces its trajectory.

    A state-dependent bound: the worst case over the box ebar at the piece start, its
    direction held at the size ``dynamics.held_error`` gives along the trajectory.
    ``controller_period`` Δ (s; default the verification's ``problem["controller_period"]``,
    None there: the continuous loop): the zero-order-hold loop, ``dt`` its RK4 substep.
    """
    err = as_error(error)
    if controller_period is None:
        controller_period = (getattr(verification, "problem", None) or {}).get("controller_period")
    period = check_controller_period(controller_period)
    state_dep = bool(getattr(err, "state_dependent", False))
    T = float(verification.horizon if horizon is None else horizon)
    if T > verification.horizon + 1e-9:
        raise ValueError(f"horizon {T} s is longer than the verification's ({verification.horizon} s)")
    if abs(T - verification.horizon) > 1e-9 and not err.time_invariant:
        raise ValueError("a horizon other than the verification's needs a time-invariant error bound")
    if not callable(failure):
        raise ValueError("value_guided needs the failure function l(x) as a callable")
    replay_margin = check_replay_margin(replay_margin)
    states = jnp.asarray(states, jnp.float32)
    B, n = states.shape
    if B:  # a wrong output count or a missing state component: a clear error, not a shape error later
        check_at_state(controller, np.asarray(states[0]), dynamics)
    if abs(T - verification.horizon) > 1e-9 and not dynamics.time_invariant(n):
        raise ValueError("a horizon other than the verification's needs time-invariant dynamics (the rollout "
                         "starts at forward time 0, V's time to go would not match)")
    if state_dep or period is not None:
        sched, ts, hs, sub = loop_arrays(T, dt, period)
    else:
        sched, ts, hs = piece_arrays(T, dt)
    K = sched.K
    kd = disturbance_count(dynamics)
    vf = verification.value
    grads = vf.gradients
    idx = jnp.asarray(saved_slice_indices(vf.times, sched.starts, T), jnp.int32)
    if state_dep:
        ebar = jnp.zeros((K, n), jnp.float32)  # unused: the bound is read along each trajectory
        ebar_max = np.asarray(error_sup(err, 0.0, T, n), np.float32)  # the global sup: every state's box fits
    else:
        ebar = jnp.asarray(admissible_bounds(err, sched, n) if period is None else sample_bounds(err, sched, n))
        ebar_max = np.asarray(ebar).max(0)
    keys = jax.random.split(jax.random.PRNGKey(0), K)
    if search is None or search == controller.worst_case_search:
        search = controller.worst_case_search
        how = controller.worst_case_label
    else:
        # an explicit search setting changes the corners' label only: an exact program ignores it
        exact = controller.worst_error_program(ebar_max, dynamics.u_lo, dynamics.u_hi) is not None
        how = controller.worst_case_label if exact else "corners" + (" + gradient search" if search else "")

    # the controller's exact worst case, where it has one, searches boxes up to the largest of the horizon
    if state_dep or period is not None:
        scan = worst_case_scan(dynamics, controller, failure, "worst", vf.grid, n, search, ebar_max=ebar_max,
                               error=err if state_dep else None, substeps=sub)
    else:
        scan = worst_case_scan(dynamics, controller, failure, "worst", vf.grid, n, search, ebar_max=ebar_max)

    def one(x0, grads):  # grads an argument: a closure constant would be embedded in the program
        xs, xh, us, es, ds, ls = scan(x0, ebar, ts, hs, idx, keys, grads)
        # fmin: a rollout that leaves the controller's domain (NaN) keeps an earlier collision
        return jnp.fmin(failure(x0), jnp.nanmin(ls)), es, ds

    run = jax.jit(jax.vmap(one, in_axes=(0, None)))
    min_l = np.empty(B, np.float32)
    errs = np.zeros((B, K, n) if keep_errors else (0,), np.float32)
    dists = np.zeros((B, K, kd) if keep_errors and kd else (0,), np.float32)
    confirmed, rml = np.zeros(B, bool), np.full(B, np.nan)
    chunks = range(0, B, batch)
    bar = progress_bar(len(chunks), progress, "value-guided falsifier")
    for c in chunks:
        ids = np.arange(c, min(c + batch, B))
        full = pad_indices(ids, batch)
        m, e, d = run(states[full], grads)
        m, e, d = np.asarray(m)[:len(ids)], np.asarray(e)[:len(ids)], np.asarray(d)[:len(ids)]
        min_l[ids] = m
        # this batch's candidates replayed now: their signals are not kept for the whole set
        cf, rm = confirm_candidates(dynamics, controller, err, failure, np.asarray(states)[ids], m,
                                    lambda i: (e[i], d[i] if kd else None), dt=dt, horizon=T, margin=replay_margin,
                                    controller_period=period)
        confirmed[ids], rml[ids] = cf, rm
        if keep_errors:
            errs[ids] = e
            if kd:
                dists[ids] = d
        bar.update(1)
    bar.close()
    return Falsification(np.asarray(states), min_l, errs, f"value-guided worst case ({how})" +
                         mode_label(state_dep, period), {}, dt, disturbances=dists, confirmed=confirmed,
                         replay_min_l=rml, replay_margin=replay_margin, controller_period=period)
