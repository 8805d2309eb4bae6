"""Does the value function's own model reach failure? A diagnostic of the grid solution.

The solve treats the closed loop as the differential inclusion

    x' in f0(x, t) + G(x, t) U(x, t) + Gd(x, t) D,   U(x, t) the control set's box,

t the forward time (0 at the start of the horizon), and V(x0) <= 0 claims that some
trajectory of it enters {l <= 0} before the horizon. ``inclusion_reach`` follows V's own
worst-case feedback in that inclusion (per control component the end of the box
minimising grad V . G u, as the Hamiltonian does, and the disturbance's worst end; in time
the slice of the control set whose interval holds t, as the solve reads it) and returns
the lowest l on each trajectory. It is integrated like the closed loop the falsifiers
simulate: pieces of dt (the last ending at the horizon exactly), one classical RK4 step per
piece, the dynamics at the stages' forward times, and the feedback chosen anew at every
stage (holding it over a piece would be another, sampled system); l is read at the piece
ends. Between the nodes, where the solve itself has no box, the box is read two ways:

* ``box="interpolated"``: multilinear interpolation of the node boxes (the model at its
  finest: where a box end changes sign across a cell, so does the interpolated one);
* ``box="cell_hull"``: the hull of the boxes at the corners of the cell (any box the
  node-based Hamiltonian draws on within one cell; where the controller's choice flips
  across a cell, both choices are open anywhere in it). A state this reaches but the
  interpolated model does not is pessimism at the grid's resolution of the control set.

What it tells about a BRT state that no falsifier reached:

* the inclusion reaches failure from it: the control set (the solver's model) allows it;
  either the set is wider than the controller's real range over the error box (an
  over-approximation, e.g. touched table cells) or the falsifiers are too weak;
* it does not, although V(x0) <= 0: V is lower than even its own model supports along its
  own worst-case feedback -- the grid solution's conservatism (numerical dissipation where
  U changes within a cell), not a counterexample the falsifiers missed. Evidence, not a
  proof: a better steering of the inclusion could still reach failure.

``inclusion_path`` returns one such trajectory and, for a table controller, the controller's
exact range over the error box at each of its states: the steps where the model's control
lies outside it are where the solve draws on controls the closed loop cannot produce there
(a node's box used away from the node).

Not a falsifier: an inclusion trajectory need not be realised by any error signal, so a
failing one proves nothing about the closed loop. No installable package simulates a
solver's differential inclusion from its control-set arrays, hence this module.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ... import _util
from ...dynamics import piece_schedule
from ...perception import error_bound, error_sup
from ...programs import program
from ...rollout import saved_slice_indices, worst_disturbance

__all__ = ["inclusion_reach", "inclusion_path", "gap_attribution"]


def _model(verification, failure, dt: float, box: str, caller: str):
    """What the V-steered inclusion needs: (dyn, grid, failure, sched, grads, idx, k_cs, lo, hi, piece).

    ``sched``: the pieces of the horizon (``dynamics.piece_schedule``); ``idx`` and ``k_cs``
    (K, 3): V's saved slice and the control set's slice at each piece's start, midpoint and
    end (the RK4 stages' forward times). ``piece`` is the scan body over (idx row, k_cs row,
    t_k, h_k): carry (x, alive), output (l(x_new) while inside, else inf; x_new; u at the
    piece's start)."""
    if box not in ("interpolated", "cell_hull"):
        raise ValueError(f"box must be 'interpolated' or 'cell_hull', got {box!r}")
    cs = verification.control_set
    if cs is None:
        raise ValueError(f"{caller} needs the verification's control set; verify a controller with a "
                         "ControlSet (monotone laws evaluated in the solve keep none)")
    if "dynamics" not in verification.problem:
        raise ValueError(f"{caller} needs the verification's dynamics: use the Verification that verify() "
                         "returned in this process (a reloaded one keeps only the value function)")
    failure = verification.problem.get("failure") if failure is None else failure
    if not callable(failure):
        raise ValueError(f"{caller} needs the failure function l(x) as a callable")
    dyn = verification.problem["dynamics"]
    vf = verification.value
    grid = vf.grid
    n = grid.ndim
    T = float(verification.horizon)
    sched = piece_schedule(T, dt)  # refuses a dt that is not finite and > 0
    K = sched.K
    # the stages' forward times: t_k, t_k + h/2 (stages 2 and 3), t_k+1
    stage_t = np.stack([sched.starts, sched.starts + 0.5 * sched.lengths, sched.ends], 1)
    grads = vf.gradients
    idx = jnp.asarray(saved_slice_indices(vf.times, stage_t.ravel(), T).reshape(K, 3), jnp.int32)
    lo, hi = jnp.asarray(cs.lo), jnp.asarray(cs.hi)
    if cs.lo.shape[0] == 1:
        k_cs = jnp.zeros((K, 3), jnp.int32)
    else:
        # the slice of the interval holding t, as ControlSet.at (and the solve) reads it
        k_cs = jnp.asarray(cs.pair_index(jnp.asarray(stage_t, jnp.float32)), jnp.int32)
    if box == "cell_hull":  # the layout Grid.cell_corners reads
        lo, hi = jax.vmap(grid.pad_periodic)(lo), jax.vmap(grid.pad_periodic)(hi)

    args = () if dyn.params is None else (dyn.params,)  # how ControlAffineDynamics passes its params
    per = np.array([grid.is_periodic(i) for i in range(n)])
    glo, ghi = jnp.asarray(grid.lo, jnp.float32), jnp.asarray(grid.hi, jnp.float32)
    wrap = grid.wrap if grid.periodic_dims else (lambda y: y)

    def clamp(x):  # inside the grid here; clamped only so that the gather stays finite
        return jnp.where(jnp.asarray(per), x, jnp.clip(x, glo, ghi))

    def inside(x):
        return jnp.all(per | ((x >= glo) & (x <= ghi)))

    def at(values, x):
        return grid.interpolate(values, clamp(x), out_of_bounds="nan")

    def bounds(lo_k, hi_k, x):
        if box == "interpolated":
            return at(lo_k, x), at(hi_k, x)
        m = lo_k.shape[-1]
        return (grid.cell_corners(lo_k, clamp(x)).reshape(-1, m).min(0),
                grid.cell_corners(hi_k, clamp(x)).reshape(-1, m).max(0))

    def slope(grads, lo, hi, y, i, k, s):
        """x' of the V-steered inclusion at state y, forward time s: per control component the
        end of the box at y minimising grad V . G u (the error adversary), and the
        disturbance's worst end, both chosen at this state (every stage chooses anew)."""
        p = at(grads[i], y)
        u_lo, u_hi = bounds(lo[k], hi[k], y)
        G = dyn.G(y, s, *args)
        u = jnp.where(p @ G > 0, u_lo, u_hi)
        out = dyn.f0(y, s, *args) + G @ u
        if dyn.Gd is not None:
            out = out + dyn.Gd(y, s, *args) @ worst_disturbance(dyn, p, y, s)
        return out, u, inside(y)

    def piece(grads, lo, hi, carry, inp):
        x, alive = carry
        i, k, t, h = inp
        # classical RK4 over the piece, the dynamics at the stages' forward times
        k1, u, in1 = slope(grads, lo, hi, x, i[0], k[0], t)
        k2, _, in2 = slope(grads, lo, hi, x + 0.5 * h * k1, i[1], k[1], t + 0.5 * h)
        k3, _, in3 = slope(grads, lo, hi, x + 0.5 * h * k2, i[1], k[1], t + 0.5 * h)
        k4, _, in4 = slope(grads, lo, hi, x + h * k3, i[2], k[2], t + h)
        x_new = wrap(x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4))
        alive = alive & in1 & in2 & in3 & in4 & inside(x_new)
        return (x_new, alive), (jnp.where(alive, failure(x_new), jnp.inf), x_new, u)

    return dyn, grid, failure, sched, grads, idx, k_cs, lo, hi, piece


def inclusion_reach(verification, states, *, failure=None, dt: float = 0.01, box: str = "interpolated",
                    batch: int = 2048, progress: bool = True) -> np.ndarray:
    """Lowest l (B,) along V-steered trajectories of the solver's differential inclusion.

    Args:
        verification: a Verification that holds its ControlSet (``verify(control_set=...)``
            or one computed by verify) for a control-affine system.
        states: (B, n) start states at forward time 0.
        failure: l(x) as a JAX function of one state (default: the verification's own).
        dt: piece length (s): one RK4 step per piece, the last piece ending at the horizon;
            the box and the steering are read anew at every stage (module docstring).
        box: "interpolated" or "cell_hull", how the box is read between nodes (module docstring).

    A trajectory that leaves the grid on a non-periodic axis stops counting there (the
    control set is not defined outside); its minimum is over the part inside.
    """
    dyn, grid, failure, sched, grads, idx, k_cs, lo, hi, piece = _model(verification, failure, dt, box,
                                                                          "inclusion_reach")
    ts, hs = jnp.asarray(sched.starts, jnp.float32), jnp.asarray(sched.lengths, jnp.float32)
    n = grid.ndim
    states = jnp.asarray(states, jnp.float32)
    if states.ndim != 2 or states.shape[1] != n:
        raise ValueError(f"states must have shape (B, {n}), got {tuple(states.shape)}")

    def build():
        def one(x0, grads, lo, hi, idx, k_cs, ts, hs):
            _, (ls, _, _) = jax.lax.scan(lambda c, i: piece(grads, lo, hi, c, i), (x0, jnp.bool_(True)),
                                         (idx, k_cs, ts, hs))
            return jnp.minimum(failure(x0), jnp.min(ls))

        return jax.jit(jax.vmap(one, in_axes=(0,) + (None,) * 7))

    run = program("inclusion", (dyn, failure), (float(dt), sched.horizon, grid, sched.K, box), build)
    out = np.empty(states.shape[0], np.float32)
    chunks = range(0, states.shape[0], batch)
    bar = _util.progress_bar(len(chunks), progress, "solver-model rollouts")
    for c in chunks:
        ids = np.arange(c, min(c + batch, states.shape[0]))
        full = _util.pad_indices(ids, batch)
        out[ids] = np.asarray(run(states[full], grads, lo, hi, idx, k_cs, ts, hs))[:len(ids)]
        bar.update(1)
    bar.close()
    return out


def inclusion_path(verification, x0, *, controller=None, error=None, failure=None, dt: float = 0.01,
                   box: str = "cell_hull", tol: float = 1e-3) -> dict:
    """One V-steered trajectory of the solver's inclusion (as ``inclusion_reach``), and where
    its control lies outside what the controller can really produce at the state.

    Args:
        x0: (n,) start state at forward time 0.
        controller, error: a controller with an exact worst-error program
            (``Controller.worst_error_program``, e.g. a TabulatedController: the enumeration
            of its interpolant's candidates) and its error bound: then the controller's range
            over the error box at each state of the path is computed exactly (the program per
            control component and sign: clipping is monotone, so each end is exact) and
            compared with the control the model used at the piece's start. The box is the
            one the control set's slice at that time was computed for (of a time-varying
            bound, ``perception.error_sup`` over the slice's interval), so the comparison
            isolates how the boxes are read between the nodes.
        tol: a control counts as outside the range when it is further than this from it.

    Returns a dict: ``times`` (K + 1,) s (the piece ends, the last the horizon), ``states``
    (K + 1, n) there, ``u`` (K, m) the model's controls at the pieces' starts (every RK4
    stage chooses anew), ``l`` (K + 1,) (inf after the path leaves the grid), ``min_l``,
    ``steps_to_min``
    (the index of the lowest l: the steps taken to get there) and, with a controller,
    ``range_lo`` / ``range_hi`` (K, m), ``outside`` (K,) bool, ``outside_steps`` and
    ``max_excess`` over the steps to the minimum (what the path to its lowest l used that the
    closed loop cannot do there).
    """
    if (controller is None) != (error is None):
        raise ValueError("give both the controller and its error bound, or neither")
    dyn, grid, failure, sched, grads, idx, k_cs, lo, hi, piece = _model(verification, failure, dt, box,
                                                                          "inclusion_path")
    if controller is not None and controller.worst_error_program(np.zeros(grid.ndim, np.float32), dyn.u_lo,
                                                                 dyn.u_hi) is None:
        raise ValueError("inclusion_path checks a path against the controller's exact range only for a controller "
                         "with an exact worst-error program (e.g. a TabulatedController); "
                         f"{type(controller).__name__}.worst_error_program gives none: pass controller=None")
    ts, hs = jnp.asarray(sched.starts, jnp.float32), jnp.asarray(sched.lengths, jnp.float32)
    x0 = jnp.asarray(x0, jnp.float32)
    if x0.shape != (grid.ndim,):
        raise ValueError(f"x0 must have shape ({grid.ndim},), got {tuple(x0.shape)}")
    run = program("inclusion_path", (dyn, failure), (float(dt), sched.horizon, grid, sched.K, box),
                  lambda: jax.jit(lambda x0, g, lo, hi, idx, k, ts, hs: jax.lax.scan(
                      lambda c, i: piece(g, lo, hi, c, i), (x0, jnp.bool_(True)), (idx, k, ts, hs))[1]))
    ls, xs, us = (np.asarray(a) for a in run(x0, grads, lo, hi, idx, k_cs, ts, hs))
    L = np.concatenate([[float(failure(x0))], ls]).astype(float)
    X = np.concatenate([np.asarray(x0)[None], xs]).astype(float)
    k_min = int(np.argmin(L))
    out = {"times": sched.times, "states": X, "u": us.astype(float), "l": L, "min_l": float(L[k_min]),
           "steps_to_min": k_min, "box": box}
    if controller is None:
        return out
    cs = verification.control_set
    if cs.lo.shape[0] == 1:
        ebar = np.stack([error_bound(error, t, grid.ndim) for t in sched.starts])
    else:
        # the error box slice k was computed on (the sup of ebar over its interval): the range
        # is compared with what the control set was computed for at that time, so what lies
        # outside it is the reading between the nodes alone
        times = np.asarray(cs.times, float)
        eb = np.stack([error_sup(error, times[k], times[k + 1], grid.ndim) for k in range(len(times) - 1)])
        ebar = eb[np.asarray(k_cs)[:, 0]]
    ebar = ebar.astype(np.float32)  # what the search sees; its program must hold these boxes
    u_lo, u_hi = jnp.asarray(dyn.u_lo), jnp.asarray(dyn.u_hi)
    worst = controller.worst_error_program(ebar.max(0), u_lo, u_hi)
    m = int(np.asarray(u_lo).size)

    def build():
        def ends(x, eb):
            def comp(c):
                e_lo, e_hi = worst(x, eb, c), worst(x, eb, -c)
                return (jnp.clip(controller.one(x + e_lo), u_lo, u_hi) @ c,
                        jnp.clip(controller.one(x + e_hi), u_lo, u_hi) @ c)

            return jax.vmap(comp)(jnp.eye(m, dtype=jnp.float32))

        return jax.jit(jax.vmap(ends))

    # one compiled range search per (controller, system, largest box): the paths of both readings share it
    ranges = program("inclusion_path_range", (controller, dyn), (tuple(ebar.max(0).tolist()),), build)
    # the states the controls were used at: x_k for piece k
    r_lo, r_hi = (np.asarray(a, float) for a in ranges(jnp.asarray(X[:-1], jnp.float32), jnp.asarray(ebar)))
    excess = np.maximum(r_lo - out["u"], out["u"] - r_hi).max(-1)
    outside = excess > tol
    out.update(range_lo=r_lo, range_hi=r_hi, outside=outside, outside_steps=int(outside[:k_min].sum()),
               max_excess=float(np.max(excess[:k_min], initial=0.0)))
    return out


def gap_attribution(verification, falsified, inclusion_min_l, *, cell_hull_min_l=None, t: float = 0.0) -> dict:
    """Split the BRT states no falsifier reached by whether the solver's model reaches failure.

    Args:
        verification: the Verification whose BRT is examined.
        falsified: a falsify.Falsification on some states.
        inclusion_min_l: ``inclusion_reach`` on the same states (B,), interpolated boxes.
        cell_hull_min_l: optionally ``inclusion_reach(box="cell_hull")`` on them (B,): then
            the states the interpolated model does not reach are split further, by whether
            the cell hull of the boxes does (pessimism at the grid's resolution) or not.
    """
    v = np.asarray(verification.at(falsified.states, t, out_of_bounds="nan"))
    m = np.asarray(inclusion_min_l)
    for name, a in (("inclusion_min_l", m), ("cell_hull_min_l", cell_hull_min_l)):
        if a is not None and np.shape(a) != v.shape:
            raise ValueError(f"{name} must have shape {v.shape} (one per state), got {np.shape(a)}")
    unknown = (v <= 0) & ~falsified.falsified
    reach = m <= 0
    out = {
        "brt_not_falsified": int(unknown.sum()),
        # the solver's model fails from these; the real closed loop was not shown to
        "reached_by_solver_model": int((unknown & reach).sum()),
        # not even the solver's model fails from these, steered by V: the grid solution's conservatism
        "not_reached_by_solver_model": int((unknown & ~reach).sum()),
        "solver_model_reaches": int(reach.sum()),
        "solver_model_reaches_outside_brt": int((reach & (v > 0)).sum()),
        "falsified_not_reached_by_solver_model": int((falsified.falsified & ~reach).sum()),
        "method": "V-steered rollouts of the solve's differential inclusion x' in f(x, U(x, t))",
    }
    if cell_hull_min_l is not None:
        hull = np.asarray(cell_hull_min_l) <= 0
        out["cell_hull"] = {
            # both choices of a controller that flips within a cell are open in all of it
            "reached_only_by_cell_hull": int((unknown & ~reach & hull).sum()),
            "not_reached_by_cell_hull": int((unknown & ~reach & ~hull).sum()),
            "reaches": int(hull.sum()),
            "reaches_outside_brt": int((hull & (v > 0)).sum()),
            "falsified_not_reached": int((falsified.falsified & ~hull).sum()),
            "method": "the same rollouts with the hull of the boxes at the corners of each cell",
        }
    return out
