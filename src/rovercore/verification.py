"""verify(): a fixed controller under a perception-error bound -> BRT, verdicts, evidence.

Times: ``horizon`` T (s) and forward times t in [0, T] (t = 0 at the start, where the
error bound is ebar(0)). ``Verification.at(x, t)`` is the value of the closed loop
started at x at forward time t with T - t to go; V <= 0 means some admissible error
signal (and disturbance) drives x into the failure set {l <= 0} before T.
"""

from __future__ import annotations

import json
import logging
import time
import warnings
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from ._util import bisect_last_true
from .bounds.control_set import (MONOTONE_NOTE, ControlSet, check_controller, check_monotone_claim, check_provenance,
                                 control_limits)
from .bounds.control_set import control_set as compute_control_set
from .bounds.range import corner_range
from .closed_loop import closed_loop_hamiltonian
from .dynamics import box_support
from .perception import as_error, describe_error, error_bound, error_sup
from .grid import Grid
from .state_error import is_state_dependent
from .hj.solve import FailureBoundary, SolverSettings, check_grid_array, solve, solve_values
from .value import ValueFunction, open_dataset, save_dataset
from . import rollout
from . import sampled_data

__all__ = ["Verification", "verify", "max_safe_scale", "load", "failure_on_grid", "outside_failure",
           "OUTSIDE_RULES"]

log = logging.getLogger("rovercore")


def failure_on_grid(failure, grid: Grid) -> np.ndarray:
    """l on the grid from a JAX function of one state or an array of the grid's shape."""
    if callable(failure):
        states = jnp.asarray(grid.states(np.float32)).reshape(-1, grid.ndim)
        vals = np.asarray(jax.vmap(failure)(states)).reshape(grid.shape)
    else:
        vals = np.asarray(failure, dtype=float)
    return np.asarray(check_grid_array(vals, grid, "failure l"))


def _check_horizon(horizon) -> float:
    try:
        T = float(horizon)
    except (TypeError, ValueError):
        raise ValueError(f"horizon must be a number of seconds, got {horizon!r}")
    if not np.isfinite(T) or T <= 0:
        raise ValueError(f"horizon must be a positive, finite time in s, got {horizon}")
    return T


def _forward_times(times, T) -> np.ndarray:
    if times is None:
        return np.array([0.0])
    t = np.atleast_1d(np.asarray(times, dtype=float))
    if t.ndim != 1 or not np.all(np.isfinite(t)):
        raise ValueError(f"times must be a 1-D list of finite forward times in [0, {T}] s")
    if np.any(t < 0) or np.any(t > T):
        raise ValueError(f"times must lie in [0, horizon] = [0, {T}] s, got {t.tolist()}")
    return np.unique(t)


# ------------------------------------------------------------------ leaving the grid
OUTSIDE_RULES = ("failure", "exit")
"""The rules for leaving the grid (``verify(outside=)``): failure (default) or a safe exit."""

OUTSIDE_NOTE = {
    "failure": ("leaving the grid through a non-periodic face counts as failure: l is replaced by min(l, -max l) "
                "at the boundary nodes where some admissible control, disturbance and time gives an outward flow "
                "(dilated by one node along the face), and the outside reads as failure there; the dynamics' time "
                "dependence is sampled at the solve's saved times (see docs/concepts/domain.md)"),
    "exit": ("leaving the grid ends the run safely (the problem's own rule): the boundary is extrapolated and "
             "what happens outside the grid is not modelled, so a trajectory that leaves and would come back "
             "or fail outside is not seen (see docs/concepts/domain.md)"),
}


def check_outside(outside) -> str:
    """The rule for trajectories that leave the grid: "failure" (sound default) or "exit"."""
    if outside not in OUTSIDE_RULES:
        raise ValueError(f"outside must be 'failure' (leaving the grid counts as failure: the sound default) or "
                         f"'exit' (leaving ends the run safely, where the problem says so), got {outside!r}")
    return outside


def _face_dilate(mask, grid: Grid, axis: int):
    """mask (*shape with 1 on ``axis``) grown by one node along every other axis (its
    3^(n-1) neighbourhood on the face; periodic axes wrap, bounded ones are cut)."""
    for j in range(grid.ndim):
        if j == axis or mask.shape[j] < 2:
            continue
        if grid.is_periodic(j):
            a, b = jnp.roll(mask, 1, j), jnp.roll(mask, -1, j)
        else:
            pad = [(0, 0)] * mask.ndim
            pad[j] = (1, 1)
            mp = jnp.pad(mask, pad)  # False beyond the ends
            n = mask.shape[j]
            a, b = jax.lax.slice_in_dim(mp, 0, n, axis=j), jax.lax.slice_in_dim(mp, 2, n + 2, axis=j)
        mask = mask | a | b
    return mask


def outside_failure(dynamics, grid: Grid, l, times, *, control_set: ControlSet | None = None, controller=None,
                    ebar=None):
    """l with leaving the grid counted as failure: ``(l_aug, FailureBoundary)``.

    A boundary node of a non-periodic axis is marked where the closed loop can flow OUT
    there: for some control u in the node's admissible box, some disturbance d in
    [d_lo, d_hi] (whatever its role in the game: conservative) and some sampled time,
    f . n > 0 with n the face's outward normal (f = f0 + G u + Gd d, the max over the
    boxes is their support function). Each face's marks are then dilated by one node
    along the face, so a crossing between two nodes is not missed.

    The outside is failure with the value -L, L = max l on the grid (1 if l <= 0
    everywhere): ``l_aug`` is min(l, -L) at the marked nodes and l elsewhere, and the
    returned FailureBoundary (pass it as ``solve(..., failure_boundary=)`` or
    ``solve_values``) makes the ghost nodes beyond a marked node read min(V, -L). The
    BRT does not depend on L (any negative value marks the same set); V inside it does.
    Why not 0: a state that reaches the face would end on a tie at V = 0, and the
    smeared jump to the safe side's l would put the BRT's edge a few nodes short.
    Traceable (gains, bounds and l may be traced).

    Args:
        dynamics: ControlAffineDynamics.
        grid: the Grid (periodic axes have no faces).
        l: (*grid.shape) failure values (l <= 0 failure).
        times: forward times (s), e.g. the solve's saved times. The dynamics' f0, G, Gd
            are evaluated at each of them when they depend on time (at the first only
            otherwise): an outward flow that exists only between two of them is missed,
            which is what the sampling assumes away.
        control_set: the admissible controls are the hull of its boxes over all its
            slices (each slice covers its interval: the hull covers the horizon).
        controller, ebar: a law declared monotone and a box (n,) holding the error bound
            at every time of the horizon (e.g. ``errors.error_sup`` over [0, T]): the
            exact corner range over x +- ebar (it contains the range at every time).
        Neither: the actuator limits [u_lo, u_hi] (sound, cruder).

    Returns:
        (l_aug (*grid.shape), FailureBoundary); its ``mask`` (*grid.shape) bool holds
        the marked nodes.
    """
    if control_set is not None and controller is not None:
        raise ValueError("outside_failure: give control_set, or controller with ebar, or neither (actuator limits)")
    if controller is not None and ebar is None:
        raise ValueError("outside_failure: a controller needs ebar, the error box (n,) holding every time's bound")
    l = jnp.asarray(l)
    dtype = l.dtype if jnp.issubdtype(l.dtype, jnp.floating) else jnp.float32
    x = grid.coordinates(dtype)
    n = grid.ndim
    u_lo_lim, u_hi_lim = jnp.asarray(dynamics.u_lo, dtype), jnp.asarray(dynamics.u_hi, dtype)
    times = np.atleast_1d(np.asarray(times, float))
    if times.ndim != 1 or times.size == 0 or not np.all(np.isfinite(times)):
        raise ValueError(f"outside_failure: times must be finite forward times (s), got {times.tolist()}")
    ts = [float(t) for t in times] if not dynamics.time_invariant(n) else [float(times[0])]
    if control_set is not None:  # the hull over all slices, once for every face
        hull_lo = jnp.min(jnp.asarray(control_set.lo, dtype), axis=0)
        hull_hi = jnp.max(jnp.asarray(control_set.hi, dtype), axis=0)
    marked = jnp.zeros(grid.shape, bool)
    for axis in range(n):
        if grid.is_periodic(axis):
            continue
        for end, sign in ((0, -1.0), (grid.shape[axis] - 1, 1.0)):
            xf = tuple(jax.lax.slice_in_dim(c, end, end + 1, axis=axis) for c in x)
            if control_set is not None:
                lo = jax.lax.slice_in_dim(hull_lo, end, end + 1, axis=axis)
                hi = jax.lax.slice_in_dim(hull_hi, end, end + 1, axis=axis)
                U = ([lo[..., j] for j in range(lo.shape[-1])], [hi[..., j] for j in range(hi.shape[-1])])
            elif controller is not None:
                lo, hi, _, _ = corner_range(controller.one, xf, jnp.asarray(ebar, dtype), u_lo_lim, u_hi_lim)
                U = ([lo[..., j] for j in range(lo.shape[-1])], [hi[..., j] for j in range(hi.shape[-1])])
            else:
                U = ([u_lo_lim[j] for j in range(u_lo_lim.shape[0])], [u_hi_lim[j] for j in range(u_hi_lim.shape[0])])
            face = jnp.zeros(xf[0].shape, bool)
            for t in ts:
                fld = dynamics.fields(xf, t)
                out = sign * fld["f0"][axis]
                for j in range(fld["G"].shape[1]):
                    out = out + box_support(sign * fld["G"][axis, j], U[0][j], U[1][j], "max")
                if dynamics.Gd is not None:
                    for k in range(fld["Gd"].shape[1]):
                        out = out + box_support(sign * fld["Gd"][axis, k], jnp.asarray(dynamics.d_lo[k], dtype),
                                                jnp.asarray(dynamics.d_hi[k], dtype), "max")
                face = face | (out > 0)
            face = _face_dilate(face, grid, axis)
            idx = [slice(None)] * n
            idx[axis] = slice(end, end + 1)
            marked = marked.at[tuple(idx)].set(marked[tuple(idx)] | face)
    # The outside's value: -max l. At 0 (the failure set's edge) a state that reaches the
    # face would end on a tie, and the solver smears the jump to the safe side's l on the
    # unsafe side (the BRT's edge a few nodes short); at -max l the jump is
    # at least as deep as it is high, so the smeared edge errs towards unsafe.
    depth = jnp.max(l)
    depth = jnp.where(depth > 0, depth, jnp.ones((), dtype)).astype(dtype)
    l_aug = jnp.where(marked, jnp.minimum(l, -depth), l)
    return l_aug, FailureBoundary(marked, -depth)


@dataclass(frozen=True)
class Verification:
    """The answer of verify(): a value function of the closed loop and what it means.

    Attributes:
        value: ValueFunction over solver times s = t - T (0 = end of the horizon).
        horizon: T (s).
        exact: True only when the Hamiltonian's min over the control set is the exact
            min over the error box (scalar control, exact range at the instant it is used;
            see docs/concepts/labels.md); V is then the exact value of the closed loop up
            to the grid's numerical error. Otherwise V is a sound lower bound and the BRT
            an over-approximation ("conservative"). Both are answers under the rule for
            leaving the grid (``description["outside"]``, docs/concepts/domain.md).
        description: JSON-ready account of what was computed; ``"outside"`` records
            the rule ("failure" or "exit") and how many boundary nodes were marked.
    """

    value: ValueFunction
    horizon: float
    exact: bool
    description: dict = field(default_factory=dict)
    control_set: ControlSet | None = None
    problem: dict = field(default_factory=dict, repr=False, compare=False)

    def _s(self, t: float) -> float:
        t = float(t)
        if not (-1e-9 <= t <= self.horizon + 1e-9):
            raise ValueError(f"t must be a forward time in [0, {self.horizon}] s, got {t}")
        return t - self.horizon

    def at(self, x, t: float = 0.0, out_of_bounds: str = "raise"):
        """V(x, t) (multilinear); x (..., n)."""
        return self.value.at(x, self._s(t), out_of_bounds=out_of_bounds)

    def is_safe(self, x, t: float = 0.0):
        """True where V(x, t) > 0: no admissible error signal reaches failure before T."""
        return np.asarray(self.at(x, t) > 0)

    def brt(self, t: float = 0.0) -> np.ndarray:
        """Boolean mask of grid nodes in the BRT at forward time t."""
        return self.value.brt(self._s(t))

    def volume(self, t: float = 0.0) -> float:
        """BRT node count times the cell volume (state units)."""
        return self.value.volume(self._s(t))

    @property
    def grid(self) -> Grid:
        """The state grid of the value function."""
        return self.value.grid

    def save(self, path) -> str:
        """Write the value function and this verification's record (netCDF or zarr by the
        path's extension); ``load`` reads it back, without the live problem."""
        ds = self.value.to_xarray()
        ds.attrs["verification"] = json.dumps({"horizon": self.horizon, "exact": self.exact,
                                               "description": self.description}, default=str)
        return save_dataset(ds, path)

    def counterexample(self, x0, **kwargs):
        """A worst-case rollout from x0 that really enters the failure set, or None
        (``rollout.counterexample``)."""
        return rollout.counterexample(self, x0, **kwargs)


def to_arrays(ver: Verification) -> dict:
    """A Verification as plain arrays (values, times, meta as JSON text): what a parallel
    unit sends back and writes; ``from_arrays`` rebuilds it (without the control set)."""
    meta = {"horizon": ver.horizon, "exact": ver.exact, "description": ver.description,
            "grid": ver.grid.describe(), "metadata": ver.value.metadata}
    return {"values": np.asarray(ver.value.values), "times": np.asarray(ver.value.times),
            "meta": np.asarray(json.dumps(meta, default=str))}


def from_arrays(arrays: dict) -> Verification:
    meta = json.loads(str(arrays["meta"]))
    g = meta["grid"]
    grid = Grid(g["lo"], g["hi"], g["shape"], g["periodic_dims"])
    vf = ValueFunction(np.asarray(arrays["values"]), np.asarray(arrays["times"]), grid, meta["metadata"])
    return Verification(vf, float(meta["horizon"]), bool(meta["exact"]), meta["description"])


def load(path) -> Verification:
    """Reload a saved Verification (netCDF or zarr)."""
    ds = open_dataset(path)
    if "verification" not in ds.attrs:
        raise ValueError(f"{path} holds no rovercore verification (no 'verification' attribute)")
    meta = json.loads(ds.attrs["verification"])
    return Verification(ValueFunction.from_xarray(ds), float(meta["horizon"]), bool(meta["exact"]),
                        meta["description"])


def _check_control_set_times(set_times, T):
    """Control-set times as given: they must start at 0 and reach the horizon."""
    if set_times is None:
        return None
    t = np.atleast_1d(np.asarray(set_times, dtype=float))
    if t.ndim != 1 or len(t) < 2 or not np.all(np.isfinite(t)):
        raise ValueError(f"control_set_times must be two or more finite forward times from 0 to the horizon {T} s, "
                         f"got {np.asarray(set_times).tolist()}")
    if abs(t[0]) > 1e-9 or t[-1] < T - 1e-9:
        raise ValueError(f"control_set_times span [{t[0]}, {t[-1]}] s; they must start at 0 and reach the horizon "
                         f"{T} s (a set is not extrapolated past its last time)")
    return t


def _monotone_boxes(err, T, n):
    """Error boxes at which a monotone law's corners are checked: the bound at a few times."""
    return np.stack([error_bound(err, t, n) for t in np.linspace(0.0, T, 5)])


def _corners_in_solve(dynamics, controller, err, grid, T, stacklevel: int):
    """(controller, m, in_solve): a controller declared monotone whose claim the samples at a
    few times (``_monotone_boxes``) do not refute has its corners evaluated in the solve;
    refuted, it comes back ``without_monotone()`` (warned) and a control set is computed.
    A state-dependent bound never has its corners in the solve (it would see one global box per
    time): the per-node control set checks the claim on its own boxes."""
    m = check_controller(controller, grid, dynamics)
    if not controller.monotone or is_state_dependent(err):
        return controller, m, False
    u_lo, u_hi = control_limits(dynamics, m)
    controller, claim = check_monotone_claim(controller, grid, _monotone_boxes(err, T, grid.ndim), u_lo, u_hi,
                                             stacklevel=stacklevel + 1)
    return controller, m, bool(claim)


def _hamiltonian(dynamics, controller, error, grid, T, set_times, method):
    if controller is None:
        raise ValueError("verify needs a controller, or a control_set (with controller=None: the set is the model)")
    err = as_error(error)
    if method not in ("auto", "corners", "control_set"):
        raise ValueError(f"method must be 'auto', 'corners' or 'control_set', got {method!r}")
    set_times = _check_control_set_times(set_times, T)
    if method == "corners" and not controller.monotone:
        raise ValueError("method='corners' needs a controller declared monotone")
    if method == "corners" and is_state_dependent(err):
        raise ValueError("method='corners' evaluates one global error box per time in the solve; a state-dependent "
                         "bound needs a box per node: use method='auto' or 'control_set' (the per-node control set)")
    in_solve, refuted = False, False
    if method in ("auto", "corners") and not is_state_dependent(err):
        declared = bool(controller.monotone)
        controller, m, in_solve = _corners_in_solve(dynamics, controller, err, grid, T, stacklevel=3)
        refuted = declared and not in_solve
    if in_solve:
        ham = closed_loop_hamiltonian(dynamics, T, controller=controller, error=err, n=grid.ndim)
        return ham, None, m == 1, f"corners of the error box at each time, in the solve ({MONOTONE_NOTE})"
    if set_times is None and not err.time_invariant:
        set_times = np.linspace(0.0, T, 101)
    cs = compute_control_set(controller, err, grid, set_times, dynamics=dynamics)
    ham = closed_loop_hamiltonian(dynamics, T, control_set=cs, n=grid.ndim)
    # the label keeps why a declared monotone law got the conservative method
    return ham, cs, cs.exact, cs.method + ("; declared monotone, refuted by sampling" if refuted else "")


def verify(dynamics, controller, error, grid: Grid, failure, horizon, *, times=None,
           accuracy: str = "very_high", method: str = "auto", control_set_times=None,
           control_set: ControlSet | None = None, saved_slices: int = 21, max_principle: bool = False,
           outside: str = "failure", progress: bool = True, controller_period=None) -> Verification:
    """Verify a fixed controller under perception error; see the module docstring.

    Args:
        dynamics: ControlAffineDynamics (its control limits clamp the controller).
        controller: a Controller (``rovercore.controllers``): an analytic law, a table, a
            network or a user's subclass; None with a hand-made ``control_set`` (the set
            is then the model).
        error: BoxError, GrowingBoxError, callable bound(t) -> (n,), or a state-dependent
            bound ebar(x, t) of the true state (StateDependentError, GridError, RegionError).
        grid: the state Grid.
        failure: l(x) as a JAX function of one state, or an array on the grid (l <= 0 failure).
        horizon: T in s (> 0).
        times: forward output times in [0, T] (default: 0 only).
        accuracy: solver preset.
        method: "auto", "corners" (a law declared monotone: its corners in the solve, exact
            for a scalar control) or "control_set" (``controller.range_bounds``). A
            state-dependent bound (``rovercore.state_error``) always takes the per-node control
            set (``control_set``: each node on the sup of ebar over its neighbourhood, rounded
            up to levels; conservative); "corners" is refused for it.
        control_set_times: forward sample times of the control set (time-varying errors).
        control_set: a precomputed ControlSet of this controller and error (reused across
            horizons: its forward times must cover [0, horizon]).
        saved_slices: evenly spaced forward times also kept (for worst-case error
            policies along rollouts, which need V at every time to go).
        outside: what leaving the grid through a non-periodic face means.
            "failure" (default, sound whatever the problem): it counts as reaching the
            failure set (``outside_failure``: l <- min(l, -max l) at the boundary nodes where
            the loop can flow out). "exit": leaving ends the run safely, for problems
            whose own rule says so; the boundary is extrapolated and nothing outside the
            grid is modelled. See docs/concepts/domain.md.
        controller_period: Delta (s), or None for the continuous loop: the controller samples
            x_hat = x(t_k) + e_k every Delta and holds its control (zero-order hold). The
            continuous loop is then verified under the error inflated by the drift over one
            period (``sampled_data.SampledDataError``): conservative, the model named in the
            answer (docs/concepts/sampled_data.md); ``problem["controller_period"]`` is Delta.
    """
    t0 = time.perf_counter()
    T = _check_horizon(horizon)
    check_outside(outside)
    fwd = _forward_times(times, T)
    base_error = error
    if controller_period is not None:  # the sampled loop is the continuous one under the inflated error
        error = sampled_data.SampledDataError(error, dynamics, controller_period, grid, T, controller=controller)
    error_bound(error, 0.0, grid.ndim)  # validates shape, finiteness, sign
    error_bound(error, T, grid.ndim)
    l = failure_on_grid(failure, grid)
    log.info("verify: grid %s, horizon %.3g s, error %s", grid.shape, T, describe_error(error))
    if controller is not None:
        check_controller(controller, grid, dynamics)
    if control_set is not None:
        check_provenance(control_set, error, grid, controller, dynamics, T)
        cs, exact, how = control_set, control_set.exact, control_set.method
        ham = closed_loop_hamiltonian(dynamics, T, control_set=cs, n=grid.ndim)
    else:
        ham, cs, exact, how = _hamiltonian(dynamics, controller, error, grid, T, control_set_times, method)
    log.info("control set: %s (%s) after %.1f s", how, "exact" if exact else "conservative",
             time.perf_counter() - t0)
    extra = np.linspace(0.0, T, max(int(saved_slices), 2))
    solver_times = np.unique(np.concatenate([[0.0, -T], fwd - T, extra - T]))[::-1]  # 0 down to -T
    l_solve, boundary = _outside_rule(outside, dynamics, grid, l, solver_times + T, cs, controller, error, T)
    if boundary.get("conservative_in_time"):
        # a node marked for the whole horizon from an outflow at some sampled time
        exact = False
    vf = solve(ham, grid, l_solve, solver_times, mode="brt", accuracy=accuracy, max_principle=max_principle,
               progress=progress, failure_boundary=boundary.pop("held"))
    log.info("HJ solve (%s, BRT): %d steps, %.1f s in all", accuracy, vf.metadata.get("steps") or -1,
             time.perf_counter() - t0)
    stability = check_stable(vf.values, l_solve, accuracy)
    rule = ("leaving the grid counts as failure" if outside == "failure"
            else "leaving the grid ends the run safely; outside the grid not modelled")
    desc = {
        "answer": (f"exact (up to the grid's numerical error; {rule})" if exact
                   else f"conservative (sound over-approximation of the BRT; {rule})"),
        "outside": boundary,
        "grid": grid.describe(), "scheme": vf.metadata["scheme"], "accuracy": accuracy,
        "error": describe_error(error), "controller": str(controller) if controller is None else controller.describe(),
        "method": how, "horizon_s": T, "forward_times_s": fwd.tolist(),
        "control_set": None if cs is None else cs.describe(), "seconds": time.perf_counter() - t0,
        "stability": stability,
    }
    if controller_period is not None:
        exact, desc = False, sampled_data.label(desc, error, rule)
    return Verification(vf, T, bool(exact), desc, cs,
                        problem={"dynamics": dynamics, "controller": controller, "error": base_error,
                                 "failure": failure, "l": l, "accuracy": accuracy,
                                 "controller_period": None if controller_period is None else error.period})


def _outside_rule(outside, dynamics, grid, l, fwd_times, cs, controller, error, T):
    """(l the solve starts from, the description's "outside" record) under the rule."""
    if outside == "exit":
        return l, {"rule": "exit", "note": OUTSIDE_NOTE["exit"], "marked_nodes": 0, "held": None}
    n = grid.ndim
    if cs is not None:
        src = {"control_set": cs}
        how = "the control set's boxes (hull over its slices)"
        box_varies = cs.lo.shape[0] > 1
    elif controller is not None:
        src = {"controller": controller, "ebar": error_sup(error, 0.0, T, n)}
        how = "the corner range over x +- sup of the error bound over [0, T]"
        box_varies = not as_error(error).time_invariant
    else:
        src, how, box_varies = {}, "the actuator limits", False
    l_aug, fb = outside_failure(dynamics, grid, l, fwd_times, **src)
    count = int(np.asarray(fb.mask).sum())
    varies = box_varies or not dynamics.time_invariant(n)
    rec = {"rule": "failure", "note": OUTSIDE_NOTE["failure"], "marked_nodes": count,
           "boundary_nodes": int(np.asarray(_boundary_mask(grid)).sum()), "controls": how,
           "dynamics_times_s": "every saved time" if not dynamics.time_invariant(n) else "time-invariant",
           # a node whose outflow exists only at some times is failure for the whole horizon: conservative
           "conservative_in_time": bool(count and varies),
           "outside_value": float(fb.level), "held": fb}
    return np.asarray(l_aug), rec


def _boundary_mask(grid: Grid):
    """Nodes on a non-periodic face (*grid.shape)."""
    m = np.zeros(grid.shape, bool)
    for axis in range(grid.ndim):
        if not grid.is_periodic(axis):
            idx = [slice(None)] * grid.ndim
            for end in (0, grid.shape[axis] - 1):
                idx[axis] = end
                m[tuple(idx)] = True
    return m


def check_stable(values, l, accuracy: str) -> dict:
    """Refuse a diverged solve (non-finite values: an error, since NaN would read as
    "safe") and flag a blown-up one (a RuntimeWarning and ``stable: False`` in the
    verification's description): V is l at some point of a trajectory, so values far
    below l's range mean the scheme blew up. (V may go somewhat
    below the grid's min l: trajectories leave the grid, where the extrapolated l can be
    lower; the floor is one whole range of l below its minimum.) Seen with the high-order
    schemes (ENO2 and up) where a table control set jumps between neighbouring nodes
    (e.g. a tabulated MPC near a heading seam): V then falls exponentially."""
    v = np.asarray(values)
    lv = np.asarray(l)
    if not np.all(np.isfinite(v)):
        raise FloatingPointError(
            f"the HJ solve diverged: {int((~np.isfinite(v)).sum())} non-finite values (accuracy {accuracy!r}). "
            "Rerun with max_principle=True (each step kept within its neighbourhood's old range), which stays "
            "bounded for control sets that jump between neighbouring nodes.")
    lmin, lmax = float(lv.min()), float(lv.max())
    floor = lmin - max(lmax - lmin, 1e-6)
    if float(v.min()) < floor:
        msg = (f"the HJ solve looks unstable: V fell to {float(v.min()):.4g}, far below the range of l on the grid "
               f"[{lmin:.4g}, {lmax:.4g}] (accuracy {accuracy!r}); the BRT errs towards unsafe there but its "
               "boundary is not trustworthy. Rerun with max_principle=True or refine the grid.")
        warnings.warn(msg, RuntimeWarning, stacklevel=3)
        return {"stable": False, "min_value": float(v.min()), "warning": msg}
    return {"stable": True, "min_value": float(v.min())}


def max_safe_scale(dynamics, controller, error, grid: Grid, failure, horizon, x0, *, tol: float = 1e-3,
                   s_max: float = 1024.0, accuracy: str = "very_high", control_set_times=None,
                   outside: str = "failure") -> dict:
    """The largest s with x0 safe under the error bound scaled by s (bisection).

    For a law declared monotone the scale is a traced parameter of one compiled solve
    (the corners are evaluated inside it); for other controllers the control set is
    recomputed for each scale and fed to the same compiled solver (its arrays are
    traced too). A declared monotone law is checked by sampling at scale 1 only (larger
    scales are not sampled). ``outside``: the rule for leaving the grid, as in verify()
    (the boundary marking is redone at every scale). Returns ``scale``, the bracket
    ``[safe, unsafe]`` and V(x0) at both ends.
    """
    T = _check_horizon(horizon)
    check_outside(outside)
    err = as_error(error)
    l = jnp.asarray(failure_on_grid(failure, grid), jnp.float32)
    fwd_times = np.linspace(0.0, T, 21)  # where time-varying dynamics are sampled for the boundary marking
    x0 = np.asarray(x0, float)
    grid.interpolate(np.zeros(grid.shape), x0)  # raises if x0 is outside the grid
    settings = SolverSettings.with_accuracy(accuracy)
    times = jnp.asarray([0.0, -T], jnp.float32)
    x0j = jnp.asarray(x0, jnp.float32)

    # refuted, the corners would be unsound: the control set (interval inclusion) instead
    controller, _, in_solve = _corners_in_solve(dynamics, controller, err, grid, T, stacklevel=2)
    if in_solve:
        ebar_sup = jnp.asarray(error_sup(err, 0.0, T, grid.ndim), jnp.float32)

        @jax.jit
        def _v(s):
            ham = closed_loop_hamiltonian(dynamics, T, controller=controller, error=err.scaled(s), n=grid.ndim)
            # every bound here scales linearly: the sup of the scaled bound is s times the sup
            l_s, held = (l, None) if outside == "exit" else outside_failure(
                dynamics, grid, l, fwd_times, controller=controller, ebar=s * ebar_sup)
            vals, _ = solve_values(settings, grid, ham, l_s, times, failure_boundary=held)
            return grid.interpolate(vals[-1], x0j, out_of_bounds="nan")

        v_x0 = lambda s: float(_v(jnp.float32(s)))
    else:
        control_set_times = _check_control_set_times(control_set_times, T)
        if control_set_times is None and not err.time_invariant:
            control_set_times = np.linspace(0.0, T, 101)

        def v_x0(s):
            cs = compute_control_set(controller, err.scaled(float(s)), grid, control_set_times, dynamics=dynamics)
            ham = closed_loop_hamiltonian(dynamics, T, control_set=cs, n=grid.ndim)
            l_s, held = (l, None) if outside == "exit" else outside_failure(dynamics, grid, l, fwd_times,
                                                                            control_set=cs)
            vals, _ = solve_values(settings, grid, ham, l_s, times, failure_boundary=held)
            return float(grid.interpolate(vals[-1], x0j, out_of_bounds="nan"))

    v0 = v_x0(0.0)
    if v0 <= 0:
        return {"scale": 0.0, "bracket": [0.0, 0.0], "value_x0": [v0, v0],
                "note": "x0 is unsafe even without perception error"}
    lo, hi, v_lo = 0.0, 1.0, v0
    v_hi = v_x0(hi)
    while v_hi > 0 and hi < s_max:
        lo, v_lo = hi, v_hi
        hi *= 2.0
        v_hi = v_x0(hi)
    if v_hi > 0:
        return {"scale": float("inf"), "bracket": [hi, float("inf")], "value_x0": [v_hi, v_hi],
                "note": f"x0 stays safe up to scale {s_max}"}
    lo, hi, v_lo, v_hi = bisect_last_true(v_x0, lo, hi, v_lo, v_hi, lambda a, b: b - a <= tol * max(1.0, a))
    return {"scale": lo, "bracket": [lo, hi], "value_x0": [v_lo, v_hi]}
