"""The lights policy: the longest safe lights-off duration d(x) from one BRT per lights-off horizon,
and its closed-loop test from the six starts with worst-case errors while the lights are off."""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from ... import parallel
from ...dynamics import loop_step, piece_schedule
from ...perception import BoxError
from ...rollout import corner_signs, worst_error
from ...value import node_gradient
from ...verification import from_arrays, to_arrays, verify
from .. import cache
from .brts import unstable
from .config import GOAL, OUTSIDE, STARTS, RoverConfig, failure
from .missions import contacts, first_index, goal_step, perfect_estimation_mission

__all__ = ["lights_unit", "simulate_lights", "LightsPolicy", "lights_policy", "LIGHTS_RULE"]

LIGHTS_RULE = ("d(x) = largest tau with V_tau(x) > 0, one BRT per tau (exact on the tau grid); failure set of "
               "the lights-off BRTs: the lights-on BRT inflated by one cell diagonal x |grad V|")
"""How d(x) is computed, for the summary and the saved maps."""
_LIGHTS_OFF_SLICES = 11  # saved slices of each lights-off BRT: the worst-case error needs V at every time to go


def lights_unit(tau, dynamics, controller, error, grid, l_off, control_set, accuracy, max_principle=False) -> dict:
    """One lights-off horizon tau (s): the BRT of ``l_off`` (the inflated lights-on BRT on
    ``grid``) with the error growing from 0, as ``verification.to_arrays``."""
    return to_arrays(verify(dynamics, controller, error, grid, l_off, float(tau), control_set=control_set,
                            accuracy=accuracy, max_principle=max_principle, progress=False,
                            saved_slices=_LIGHTS_OFF_SLICES, outside=OUTSIDE))


def _lights_scan(dyn, ctrl, rate, taus, vers, starts, duration: float, dt: float):
    """The lights policy's closed loop from every start at once (one compiled, vmapped scan).

    Returns (xs (B, K, n) states after each piece, x_hat (B, K, n) estimates, off (B, K)
    lights off on the piece, switch (B, K) the off-period ends with it, l (B, K) l at the
    piece's end, tau index (B, K) of the running off-period), K the pieces of ``duration``."""
    grid = vers[taus[0]].grid
    n = grid.ndim
    V0 = jnp.asarray(np.stack([np.asarray(vers[t].value.values[-1]) for t in taus]), jnp.float32)
    # not ValueFunction.gradients: cached on every tau's value function, it would hold a second
    # copy of every gradient for the lifetime of the verifications
    grads = jnp.asarray(np.stack([np.stack([node_gradient(grid, v) for v in vers[t].value.values]) for t in taus]),
                        jnp.float32)
    s_times = jnp.asarray(np.stack([np.asarray(vers[t].value.times, float) for t in taus]), jnp.float32)
    tau_arr = jnp.asarray(taus, jnp.float32)
    tau_steps = jnp.asarray([int(round(t / dt)) for t in taus], jnp.int32)
    sched = piece_schedule(duration, dt)
    t_k, h_k = jnp.asarray(sched.starts, jnp.float32), jnp.asarray(sched.lengths, jnp.float32)
    u_lo, u_hi = jnp.asarray(dyn.u_lo), jnp.asarray(dyn.u_hi)
    pi = lambda xh: jnp.clip(ctrl.one(xh), u_lo, u_hi)
    signs = corner_signs(n)
    search = not ctrl.monotone
    rate = jnp.asarray(rate, jnp.float32)
    n_tau = len(taus)

    # the value functions and gradients are arguments, not closure constants: captured, XLA
    # would embed them in the compiled program
    def one(x0, V0, grads, s_times):
        def step(carry, k):
            x, remaining, tau_index, elapsed = carry
            vals = jax.vmap(lambda V: grid.interpolate(V, x, out_of_bounds="nan"))(V0)
            ok = jnp.where(jnp.isfinite(vals), vals > 0, False)
            best = jnp.where(ok.any(), n_tau - 1 - jnp.argmax(ok[::-1]), -1)
            start = (remaining == 0) & (best >= 0)
            remaining = jnp.where(start, tau_steps[jnp.maximum(best, 0)], remaining)
            tau_index = jnp.where(start, best, tau_index)
            elapsed = jnp.where(start, 0, elapsed)
            off = remaining > 0
            t_elapsed = elapsed.astype(jnp.float32) * dt
            s = t_elapsed - tau_arr[tau_index]
            st = s_times[tau_index]
            k = jnp.argmin(jnp.where(st >= s - 1e-6, st - s, jnp.inf))
            p = grid.interpolate(grads[tau_index, k], x, out_of_bounds="nan")
            p = jnp.where(jnp.isfinite(p), p, 0.0)
            e = jnp.where(off, worst_error(dyn, pi, p, x, rate * t_elapsed, signs, search, t_k[k]), 0.0)
            # e held over the piece, the control re-evaluated at every stage: the loop of the
            # falsifiers and rollouts (dynamics.loop_step)
            x_new = loop_step(dyn, pi, x, t_k[k], h_k[k], e)
            remaining_new = jnp.where(off, remaining - 1, 0)
            return ((x_new, remaining_new, tau_index, elapsed + 1),
                    (x_new, x + e, off, off & (remaining_new == 0), failure(x_new), tau_index))

        init = (x0, jnp.int32(0), jnp.int32(0), jnp.int32(0))
        return jax.lax.scan(step, init, jnp.arange(sched.K))[1]

    outputs = jax.jit(jax.vmap(one, in_axes=(0, None, None, None)))(jnp.asarray(starts, jnp.float32), V0, grads,
                                                                     s_times)
    return tuple(np.asarray(a) for a in outputs), sched.K


def _segments(off, switch, tau_index, ls, taus, end: int, dt: float) -> list[dict]:
    """Run-length segments of one run's lights state over its mission (steps 0 .. end - 1): an
    off-period ends at its switch-on step or where another tau starts."""
    segments, k = [], 0
    while k < end:
        j = k
        while j < end and off[j] == off[k] and (not off[k] or tau_index[j] == tau_index[k]) and not (
                j > k and off[k] and switch[j - 1]):
            j += 1
        segments.append({"t0": k * dt, "duration": (j - k) * dt, "lights": "off" if off[k] else "on",
                         **({"tau": float(taus[tau_index[k]])} if off[k] else {}),
                         "min_l": float(np.nanmin(ls[k:j])) if np.isfinite(ls[k:j]).any() else None})
        k = j
    return segments


def simulate_lights(dyn, ctrl, rate, taus, vers, starts, duration: float, dt: float, goal=GOAL,
                    goal_radius: float = 0.5) -> dict:
    """The lights policy from every start at once, as one compiled scan (vmapped).

    At each step with no off-period running: d = the largest tau with V_tau(x, 0) > 0; if
    there is one the lights go off for d (error growing as rate * t from 0, the worst case
    of V_tau at time to go d - t, as in ``rollout(policy="worst")``), else they stay on
    for the step (zero error). The switch-on instant at the end of an off-period counts
    one step of lights on. Each step is a piece of the falsifiers' loop (``dynamics.loop_step``:
    the error held, the control re-evaluated at every RK4 stage).

    The mission of a run ends at the first state within ``goal_radius`` (m) of ``goal``, or
    at the first state off the value functions' grid (d(x) is undefined there and the
    lights stay on), else at ``duration``; ``lights_on_fraction`` and the segments count the
    mission only (after the goal the rover drives on, which says nothing about the policy).
    Collisions are judged on the mission too (``collided``); one later, when the rover
    drives on past the goal under a controller with no task left, is reported apart
    (``collided_after_mission``, with the lights' state at that first contact).

    Args: ``rate`` (n,) error growth per s; ``taus`` the lights-off horizons (s) and ``vers``
    {tau: Verification} their BRTs (the same number of saved slices); ``starts`` (B, n).
    Returns {"runs": one dict per start}.
    """
    grid = vers[taus[0]].grid
    slice_counts = {len(vers[t].value.times) for t in taus}
    if len(slice_counts) != 1:
        raise ValueError(f"the lights-off value functions need the same number of saved slices, got {slice_counts}")
    (xs, xh, off, switch, ls, tau_index), K = _lights_scan(dyn, ctrl, rate, taus, vers, starts, duration, dt)
    runs = []
    glo, ghi = np.asarray(grid.lo), np.asarray(grid.hi)
    periodic = np.array([grid.is_periodic(i) for i in range(grid.ndim)])
    for b, x0 in enumerate(starts):
        X = np.concatenate([np.asarray(x0, np.float32)[None], xs[b]], 0)
        off_grid = ~np.all(np.isfinite(X[:K]) & (periodic | ((X[:K] >= glo) & (X[:K] <= ghi))), 1)
        ends = [(k, why) for k, why in ((goal_step(X[:K], goal, goal_radius), "goal"),
                                        (first_index(off_grid), "left_grid"))
                if k is not None]
        end, why = min(ends) if ends else (K, "duration")  # steps 0 .. end - 1 are the mission
        on_points = np.concatenate([X[:end][~off[b, :end]], xs[b][:end][switch[b, :end]]], 0)
        on_steps = int((~off[b, :end]).sum()) + int(switch[b, :end].sum())
        # ls[b, k] is l at X[k + 1]: the mission's states X[1 .. end]
        hit = contacts(ls[b])
        late = np.flatnonzero(hit[end:])
        runs.append({"x0": list(x0), "collided": bool(hit[:end].any()),
                     "collided_after_mission": bool(late.size),
                     "lights_at_collision_after_mission": (None if not late.size else
                                                           "off" if off[b, end + late[0]] else "on"),
                     "left_domain": bool(not np.all(np.isfinite(X))),
                     "segments": _segments(off[b], switch[b], tau_index[b], ls[b], taus, end, dt),
                     "x": X.tolist(), "x_hat": xh[b].tolist(), "lights_on_points": on_points.tolist(),
                     "end": why, "end_step": end, "mission_time_s": end * dt, "lights_on_steps": on_steps,
                     "lights_on_fraction": on_steps / max(end, 1)})
    return {"runs": runs}


@dataclass(frozen=True)
class LightsPolicy:
    """One controller's lights policy and its test.

    Attributes:
        summary: the summary's entry (collisions, lights-on fraction, missions, the always-on
            comparison, the taus, the rule, unstable solves); see ``to_json``.
        runs: ``simulate_lights``'s runs from the six starts.
        maps: {"lights_off_duration": d(x) (s) on the grid, "lights_on_value": V of the lights-on BRT}.
    """

    summary: dict
    runs: list
    maps: dict

    @property
    def taus(self) -> list:
        """The lights-off horizons (s), ascending."""
        return self.summary["taus"]

    def to_json(self) -> dict:
        """The summary's entry for this controller (no runs, no grid arrays)."""
        return dict(self.summary)


def _lights_off_failure(cfg: RoverConfig, dyn, ctrl, grid):
    """(lights-on Verification, V of the lights-on BRT at t = 0, the lights-off failure set):
    the lights-on BRT (zero error) inflated by the grid's numerical error (one cell diagonal x
    |grad V|, the soundness reports' margin): err towards "unsafe"."""
    on = verify(dyn, ctrl, BoxError([0.0, 0.0, 0.0]), grid, failure, max(cfg.horizons), accuracy=cfg.accuracy,
                max_principle=cfg.max_principle, progress=False, saved_slices=2, outside=OUTSIDE)
    v_on = np.asarray(on.value.values[-1])
    margin = float(np.linalg.norm(grid.spacing)) * np.linalg.norm(node_gradient(grid, v_on), axis=-1)
    return on, v_on, v_on - margin


def lights_policy(cfg: RoverConfig, dyn, ctrl, err, grid, cs, out=None, name="ctrl") -> LightsPolicy:
    """The longest safe lights-off duration d(x) and its closed-loop test.

    The lights-on BRT (zero error, the longest horizon) is the failure set; for every tau on
    the tau grid one BRT with the error growing from 0 (lights switched off at t = 0) over
    horizon tau gives V_tau; d(x) = the largest tau with V_tau(x) > 0 (0 if none): exact on
    the tau grid, one solve per tau. Policy: when the lights go off at x, keep them off for
    d(x), then switch them on (the error resets) and repeat; with d(x) = 0 they stay on for
    one step. Simulated for ``lights_duration`` s from the six start states with worst-case
    errors. The horizons are units of ``rovercore.parallel`` (resumable in ``out``).
    """
    on, v_on, l_off = _lights_off_failure(cfg, dyn, ctrl, grid)
    units = [parallel.Unit(f"lights-{name}-tau{tau:g}", {"tau": float(tau)}) for tau in cfg.lights_taus]
    key = cache.key("rover-lights", name, ctrl.fingerprint(), cfg.error_rate, cfg.grid, cfg.accuracy, cfg.time_slices,
                    max(cfg.horizons), cfg.max_principle)
    res = parallel.run_units(lights_unit, units, out, key=key, shared={
        "dynamics": dyn, "controller": ctrl, "error": err, "grid": grid, "l_off": l_off, "control_set": cs,
        "accuracy": cfg.accuracy, "max_principle": cfg.max_principle}, scheduler=cfg.scheduler, resume=cfg.resume,
        progress=cfg.progress, desc=f"lights-off BRTs ({name})",
        # XLA already runs one solve on every core: "auto" keeps the horizons in this process (one
        # compile, no shipping of the control set); an address or "local" still spreads them
        min_cluster_units=1 << 30)
    res.raise_failed()
    vers = {tau: from_arrays(res.results[u.name]) for tau, u in zip(cfg.lights_taus, units)}
    taus = sorted(cfg.lights_taus)
    d_map = np.zeros(grid.shape, np.float32)
    for tau in taus:  # ascending: the largest tau whose BRT leaves x out wins
        d_map = np.where(np.asarray(vers[tau].value.values[-1]) > 0, np.float32(tau), d_map)
    runs = simulate_lights(dyn, ctrl, np.asarray(cfg.error_rate, np.float32), taus, vers, STARTS,
                           cfg.lights_duration, cfg.dt, GOAL, cfg.goal_radius)["runs"]
    mission_steps = sum(r["end_step"] for r in runs)
    always_on, always_on_late = [], []
    for x0 in STARTS:  # the same mission rule: start to goal, later contacts apart
        *_, collided, late = perfect_estimation_mission(dyn, ctrl, x0, cfg.lights_duration, cfg)
        always_on.append(collided)
        always_on_late.append(late)
    unstable_solves = [u for tau, v in vers.items() for u in unstable(v, controller=name, lights_off_tau=tau)]
    unstable_solves += unstable(on, controller=name, lights_on=True)
    ends = [r["end"] for r in runs]
    summary = {"unstable_solves": unstable_solves, "collisions": sum(r["collided"] for r in runs),
               # after the goal (the rover drives on; not the policy's task): reported, not hidden
               "collisions_after_mission": int(sum(r["collided_after_mission"] for r in runs)),
               # over the six missions' time together (start to goal, or to the grid's edge)
               "lights_on_fraction": sum(r["lights_on_steps"] for r in runs) / max(mission_steps, 1),
               "mission_time_s": mission_steps * cfg.dt,
               "missions_ended": {w: ends.count(w) for w in ("goal", "left_grid", "duration") if w in ends},
               "collided": [bool(r["collided"]) for r in runs], "always_on_collided": always_on,
               "always_on_collisions": int(sum(always_on)),
               "always_on_collisions_after_mission": int(sum(always_on_late)), "always_on_fraction": 1.0,
               "taus": taus, "rule": LIGHTS_RULE}
    return LightsPolicy(summary, runs, {"lights_off_duration": d_map, "lights_on_value": v_on})
