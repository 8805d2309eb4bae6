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

from .bounds.control_set import ControlSet
from .bounds.control_set import check_controller, check_provenance
from .bounds.control_set import control_set as compute_control_set
from .closed_loop import closed_loop_hamiltonian
from .errors import as_error, describe_error, error_bound
from .grid import Grid
from .hj.solve import SolverSettings, check_grid_array, solve, solve_values
from .value import ValueFunction, open_dataset, save_dataset

__all__ = ["Verification", "verify", "max_safe_scale", "load", "failure_on_grid"]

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
            an over-approximation ("conservative").
        description: JSON-ready account of what was computed.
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
        return self.value.grid

    def save(self, path) -> str:
        ds = self.value.to_xarray()
        ds.attrs["verification"] = json.dumps({"horizon": self.horizon, "exact": self.exact,
                                               "description": self.description}, default=str)
        return save_dataset(ds, path)

    def counterexample(self, x0, **kwargs):
        """A worst-case rollout from x0 that really enters the failure set, or None."""
        from .rollout import counterexample

        return counterexample(self, x0, **kwargs)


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


def _check_cs_times(cs_times, T):
    """Control-set times as given: they must start at 0 and reach the horizon."""
    if cs_times is None:
        return None
    t = np.atleast_1d(np.asarray(cs_times, dtype=float))
    if t.ndim != 1 or len(t) < 2 or not np.all(np.isfinite(t)):
        raise ValueError(f"control_set_times must be two or more finite forward times from 0 to the horizon {T} s, "
                         f"got {np.asarray(cs_times).tolist()}")
    if abs(t[0]) > 1e-9 or t[-1] < T - 1e-9:
        raise ValueError(f"control_set_times span [{t[0]}, {t[-1]}] s; they must start at 0 and reach the horizon "
                         f"{T} s (a set is not extrapolated past its last time)")
    return t


def _monotone_boxes(err, T, n):
    """Error boxes at which a monotone law's corners are checked: the bound at a few times."""
    return np.stack([error_bound(err, t, n) for t in np.linspace(0.0, T, 5)])


def _hamiltonian(dynamics, controller, error, grid, T, cs_times, method):
    import dataclasses

    from .bounds.control_set import MONOTONE_NOTE, _refuted_warning, refute_monotone
    from .bounds.control_set import _limits
    from .controllers.analytic import AnalyticController

    err = as_error(error)
    if method not in ("auto", "corners", "control_set"):
        raise ValueError(f"method must be 'auto', 'corners' or 'control_set', got {method!r}")
    cs_times = _check_cs_times(cs_times, T)
    in_solve = isinstance(controller, AnalyticController) and controller.monotone and method in ("auto", "corners")
    if method == "corners" and not in_solve:
        raise ValueError("method='corners' needs an AnalyticController declared monotone")
    if in_solve:
        u_lo, u_hi = _limits(dynamics, controller, grid)
        found = refute_monotone(controller, grid, _monotone_boxes(err, T, grid.ndim), u_lo, u_hi)
        if found is not None:
            warnings.warn(_refuted_warning(controller, found), UserWarning, stacklevel=3)
            controller = dataclasses.replace(controller, monotone=False)
            in_solve = False
    if in_solve:
        ham = closed_loop_hamiltonian(dynamics, T, controller=controller, error=err, n=grid.ndim)
        m = int(np.asarray(controller(jnp.zeros((1, grid.ndim), jnp.float32))).shape[-1])
        return ham, None, m == 1, f"corners of the error box at each time, in the solve ({MONOTONE_NOTE})"
    if cs_times is None and not err.time_invariant:
        cs_times = np.linspace(0.0, T, 101)
    cs = compute_control_set(controller, err, grid, cs_times, dynamics=dynamics)
    ham = closed_loop_hamiltonian(dynamics, T, control_set=cs, n=grid.ndim)
    return ham, cs, cs.exact, cs.method


def verify(dynamics, controller, error, grid: Grid, failure, horizon, *, times=None,
           accuracy: str = "very_high", method: str = "auto", control_set_times=None,
           control_set: ControlSet | None = None, saved_slices: int = 21, max_principle: bool = False,
           progress: bool = True) -> Verification:
    """Verify a fixed controller under perception error; see the module docstring.

    Args:
        dynamics: ControlAffineDynamics (its control limits clamp the controller).
        controller: AnalyticController (TabulatedController and NNs: later issues).
        error: BoxError, GrowingBoxError or callable bound(t) -> (n,).
        grid: the state Grid.
        failure: l(x) as a JAX function of one state, or an array on the grid (l <= 0 failure).
        horizon: T in s (> 0).
        times: forward output times in [0, T] (default: 0 only).
        accuracy: solver preset.
        method: "auto", "corners" (monotone analytic law, exact) or "control_set".
        control_set_times: forward sample times of the control set (time-varying errors).
        control_set: a precomputed ControlSet of this controller and error (reused across
            horizons: its forward times must cover [0, horizon]).
        saved_slices: evenly spaced forward times also kept (for worst-case error
            policies along rollouts, which need V at every time to go).
    """
    t0 = time.perf_counter()
    T = _check_horizon(horizon)
    fwd = _forward_times(times, T)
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
    vf = solve(ham, grid, l, solver_times, mode="brt", accuracy=accuracy, max_principle=max_principle,
               progress=progress)
    log.info("HJ solve (%s, BRT): %d steps, %.1f s in all", accuracy, vf.metadata.get("steps") or -1,
             time.perf_counter() - t0)
    stability = check_stable(vf.values, l, accuracy)
    desc = {
        "answer": ("exact (up to the grid's numerical error)" if exact
                   else "conservative (sound over-approximation of the BRT)"),
        "grid": grid.describe(), "scheme": vf.metadata["scheme"], "accuracy": accuracy,
        "error": describe_error(error), "controller": getattr(controller, "describe", lambda: str(controller))(),
        "method": how, "horizon_s": T, "forward_times_s": fwd.tolist(),
        "control_set": None if cs is None else cs.describe(), "seconds": time.perf_counter() - t0,
        "stability": stability,
    }
    return Verification(vf, T, bool(exact), desc, cs,
                        problem={"dynamics": dynamics, "controller": controller, "error": error,
                                 "failure": failure, "l": l, "accuracy": accuracy})


def check_stable(values, l, accuracy: str) -> dict:
    """Refuse a diverged solve (non-finite values: an error, since NaN would read as
    "safe") and flag a blown-up one (a RuntimeWarning and ``stable: False`` in the
    verification's description): V is l at some point of a trajectory, so values far
    below l's range mean the scheme blew up. (V may go somewhat
    below the grid's min l: trajectories leave the grid, where the extrapolated l can be
    lower; the floor is one whole range of l below its minimum.) Seen with the high-order
    schemes (ENO2 and up) where a table control set jumps between neighbouring nodes (the
    rover MPC near the theta = +-pi seam): V falls exponentially there, to -1e7 in 3 s."""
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
                   s_max: float = 1024.0, accuracy: str = "very_high", control_set_times=None) -> dict:
    """The largest s with x0 safe under the error bound scaled by s (bisection).

    For a monotone analytic law the scale is a traced parameter of one compiled solve
    (the corners are evaluated inside it); for other controllers the control set is
    recomputed for each scale and fed to the same compiled solver (its arrays are
    traced too). A declared monotone law is checked by sampling at scale 1 only (larger
    scales are not sampled). Returns ``scale``, the bracket ``[safe, unsafe]`` and V(x0) at both ends.
    """
    from .controllers.analytic import AnalyticController

    T = _check_horizon(horizon)
    err = as_error(error)
    l = jnp.asarray(failure_on_grid(failure, grid), jnp.float32)
    x0 = np.asarray(x0, float)
    grid.interpolate(np.zeros(grid.shape), x0)  # raises if x0 is outside the grid
    settings = SolverSettings.with_accuracy(accuracy)
    times = jnp.asarray([0.0, -T], jnp.float32)
    x0j = jnp.asarray(x0, jnp.float32)

    check_controller(controller, grid, dynamics)
    if isinstance(controller, AnalyticController) and controller.monotone:
        import dataclasses

        from .bounds.control_set import _limits, _refuted_warning, refute_monotone

        u_lo, u_hi = _limits(dynamics, controller, grid)
        found = refute_monotone(controller, grid, _monotone_boxes(err, T, grid.ndim), u_lo, u_hi)
        if found is not None:  # corners would be unsound: the interval inclusion instead
            warnings.warn(_refuted_warning(controller, found), UserWarning, stacklevel=2)
            controller = dataclasses.replace(controller, monotone=False)
    if isinstance(controller, AnalyticController) and controller.monotone:
        @jax.jit
        def _v(s):
            ham = closed_loop_hamiltonian(dynamics, T, controller=controller, error=err.scaled(s), n=grid.ndim)
            vals, _ = solve_values(settings, grid, ham, l, times)
            return grid.interpolate(vals[-1], x0j, out_of_bounds="nan")

        v_x0 = lambda s: float(_v(jnp.float32(s)))
    else:
        control_set_times = _check_cs_times(control_set_times, T)
        if control_set_times is None and not err.time_invariant:
            control_set_times = np.linspace(0.0, T, 101)

        def v_x0(s):
            cs = compute_control_set(controller, err.scaled(float(s)), grid, control_set_times, dynamics=dynamics)
            ham = closed_loop_hamiltonian(dynamics, T, control_set=cs, n=grid.ndim)
            vals, _ = solve_values(settings, grid, ham, l, times)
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
    while hi - lo > tol * max(1.0, lo):
        mid = 0.5 * (lo + hi)
        v_mid = v_x0(mid)
        if v_mid > 0:
            lo, v_lo = mid, v_mid
        else:
            hi, v_hi = mid, v_mid
    return {"scale": lo, "bracket": [lo, hi], "value_x0": [v_lo, v_hi]}
