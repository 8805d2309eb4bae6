"""The taxiing study under a state-dependent error bound calibrated per region of the crosstrack
position, beside the global calibrated box at the same guarantee.

Errors with their true states (real: a CSV with true-state columns; or the *synthetic*
state-dependent generator ``synthetic_state_errors``) are calibrated twice with
``ErrorSamples.calibrated(alpha, delta)``: once per region of p_x (a ``RegionError``, each region
with its own guarantee) and once on all samples (one box). Both are verified (safe set on the
(p_x, theta) plane, V(x0)), get an error budget (the largest safe multiple at x0) and a design
sweep of the gains; with ``controller_period`` both are also verified as sampled-data loops
(``verify(controller_period=...)``) to show the cost of sampling.

A grid node stands for the states around it: wherever a solve here is given per-node error
boxes (the budget's and the design sweep's traced solves), a node's box is the sup of the bound
over the closed box of the grid cells touching it (x +- one spacing, cut at the grid's faces),
the neighbourhood of ``bounds.state_sets.node_boxes``, without verify()'s rounding up to a few
levels (so those solves are at most as conservative as verify()'s).
"""

from __future__ import annotations

import functools
import inspect
import json
import math
import os
from dataclasses import dataclass, replace
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..._util import bisect_last_true, stage
from ...bounds import state_sets
from ...bounds.range import corner_range
from ...closed_loop import closed_loop_hamiltonian
from ...grid import Grid
from ...hj.solve import SolverSettings, solve_values
from ...perception import BoxError, ErrorSamples
from ...state_error import RegionError
from ...verification import outside_failure, verify
from .model import failure_fn, problem

__all__ = ["errors_given_cte", "synthetic_state_errors", "load_state_errors", "calibrated_bounds", "on_grid", "node_boxes",
           "value_at_x0_nodes_fn", "error_budget", "state_dependent_study", "region_payload", "from_payload"]

DEG = math.pi / 180.0


def errors_given_cte(rng, cte) -> np.ndarray:
    """SYNTHETIC errors (N, 2) (m, rad) drawn with ``rng`` at true crosstrack positions cte (N,)
    (m), the law of ``synthetic_errors`` and ``synthetic_state_errors``: Gaussian with mean
    0.09 m / 1.07 deg and std 1.68 m / 3.16 deg where |cte| < 8 m, Student-t (5 degrees of
    freedom) with std 3.5 m / 9 deg where |cte| >= 8 m (SYNTHETIC, calibrated to the published
    TinyTaxiNet statistics of shared/data/taxinet/README.md)."""
    n = len(cte)
    off = np.abs(cte) >= 8.0
    gauss = rng.standard_normal((n, 2))
    heavy = rng.standard_t(5, (n, 2)) / math.sqrt(5.0 / 3.0)  # unit variance
    t = np.where(off[:, None], heavy, gauss)
    sd = np.where(off[:, None], [3.5, 9.0], [1.68, 3.16])
    e = np.array([0.09, 1.07]) + sd * t
    e[:, 1] *= DEG
    return e


def synthetic_state_errors(n: int = 20000, seed: int = 0, lo=(-11.0, -0.49), hi=(11.0, 0.49)):
    """SYNTHETIC state-dependent TaxiNet-like errors with their true states: (errors (N, 2) in
    (m, rad), states (N, 2) (p_x m, theta rad)).

    The true states are uniform on the box [lo, hi] (p_x, theta) (default: the study's grid),
    so every region of the crosstrack has data; the error given the state is the distribution of
    ``synthetic_errors`` (std 1.68 m / 3.16 deg for |p_x| < 8 m, heavier-tailed with std
    3.5 m / 9 deg for |p_x| >= 8 m), which does not depend on theta."""
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    states = lo + (hi - lo) * rng.uniform(size=(n, 2))
    return errors_given_cte(rng, states[:, 0]), states


def load_state_errors(config) -> tuple[ErrorSamples, str]:
    """(samples with their true states (p_x m, theta rad), a label saying real or synthetic)."""
    if config.errors_csv:
        if not config.state_columns:
            raise ValueError("a state-dependent bound needs the true states of the errors: give --state-columns "
                             "CTE_TRUE,HE_TRUE (e.g. cte_true_m,he_true_deg for the TinyTaxiNet CSV)")
        to_rad = DEG if config.he_in_degrees else 1.0
        s = ErrorSamples.from_csv(config.errors_csv, [config.cte_column, config.he_column], scale=[1.0, to_rad],
                                  state_columns=list(config.state_columns), state_scale=[1.0, to_rad])
        return s, f"real: {os.path.basename(config.errors_csv)} ({len(s.errors)} samples, with true states)"
    e, x = synthetic_state_errors(config.synthetic_samples, config.seed, (config.lo[0], config.lo[2]),
                                  (config.hi[0], config.hi[2]))
    return (ErrorSamples(e, names=("e_px", "e_theta"), states=x, state_names=("p_x", "theta")),
            f"SYNTHETIC state-dependent TaxiNet-like errors ({config.synthetic_samples} samples, seed {config.seed}; "
            "true states uniform on the grid's (p_x, theta) box)")


def calibrated_bounds(config, samples: ErrorSamples) -> tuple[RegionError, BoxError]:
    """(the bound calibrated per region of p_x at ``config.region_edges``, the box calibrated on
    all samples), both at ``config.calibration_alpha`` / ``calibration_delta``, componentwise, on
    the (p_x, theta) state."""
    a, d = config.calibration_alpha, config.calibration_delta
    region = samples.calibrated(a, d, regions=((0,), [tuple(config.region_edges)]), fallback=config.fallback)
    return region, samples.calibrated(a, d)


def on_grid(error, ndim: int):
    """A (p_x, theta) bound on a grid of ``ndim`` 2 or 3 (p_x, p_y, theta; p_y perceived
    exactly: a zero half-width inserted)."""
    if ndim == 2:
        return error
    if isinstance(error, BoxError):
        b = np.asarray(error.bound, float)
        return BoxError([b[0], 0.0, b[1]], guarantee=error.guarantee)
    b = np.asarray(error.boxes, float)
    b3 = np.concatenate([b[..., :1], np.zeros_like(b[..., :1]), b[..., 1:]], -1)
    comps = tuple({0: 0, 1: 2}[c] for c in error.components)
    return RegionError(comps, error.edges, b3, guarantee=error.guarantee)


def node_boxes(error, grid: Grid) -> np.ndarray:
    """Per node the sup of a time-invariant bound over the node's neighbourhood (the closed box
    of the cells touching it, ``bounds.state_sets.node_boxes``), not rounded to levels as the
    control sets of verify() are: (*grid.shape, n); a BoxError's box at every node."""
    if isinstance(error, BoxError):
        return np.broadcast_to(np.asarray(error.bound, float), grid.shape + (grid.ndim,)).copy()
    return np.asarray(state_sets.node_boxes(error, grid, [0.0])[0], float)


def value_at_x0_nodes_fn(config, grid_shape=None):
    """A jitted (node boxes (*grid.shape, n), gains (2,)) -> V(x0) (m): per-node error boxes and
    the gains traced, one compile per grid.

    The monotone law's corners are evaluated at every node over x +- that node's box (the box
    broadcasts per node in the corner range), so the control set is exact for the given boxes.
    Leaving the grid counts as failure, the boundary nodes marked with the same per-node control
    ranges (``outside_failure`` given them as a one-slice control set)."""
    dyn, ctrl, grid, failure, x0 = problem(config, grid_shape=grid_shape)
    settings = SolverSettings.with_accuracy(config.accuracy)
    l = jnp.asarray(failure, jnp.float32)
    times = jnp.asarray([0.0, -config.horizon], jnp.float32)
    x0_f32 = jnp.asarray(x0, jnp.float32)

    @jax.jit
    def v(boxes, gains):
        controller = ctrl.with_params(jnp.stack([gains[0], gains[1], jnp.float32(config.phi_max)]))
        per_node = BoxError(jnp.reshape(boxes, (-1, grid.ndim)))  # (N, n), C order as the corner range's nodes
        ham = closed_loop_hamiltonian(dyn, config.horizon, controller=controller, error=per_node, n=grid.ndim)
        u_lo, u_hi = jnp.asarray(dyn.u_lo, jnp.float32), jnp.asarray(dyn.u_hi, jnp.float32)
        lo, hi, _, _ = corner_range(controller.one, grid.coordinates(jnp.float32),
                                    jnp.reshape(boxes, (-1, grid.ndim)), u_lo, u_hi)
        l_marked, boundary = outside_failure(dyn, grid, l, [0.0], control_set=_Ranges(lo[None], hi[None]))
        vals, _ = solve_values(settings, grid, ham, l_marked, times, failure_boundary=boundary)
        return grid.interpolate(vals[-1], x0_f32, out_of_bounds="nan")

    return v, grid


def error_budget(v_of_scale, tol: float = 1e-3, s_max: float = 64.0) -> dict:
    """The largest s with V(x0) > 0 under the bound scaled by s (bisection on [0, s_max]):
    ``scale`` (the safe end), ``bracket`` [safe, unsafe] and ``value_x0`` at both ends."""
    v1 = v_of_scale(1.0)
    lo, hi, v_lo, v_hi = (1.0, None, v1, None) if v1 > 0 else (0.0, 1.0, None, v1)
    if hi is None:
        s = 2.0
        while s <= s_max:
            vs = v_of_scale(s)
            if not vs > 0:
                hi, v_hi = s, vs
                break
            lo, v_lo, s = s, vs, 2 * s
        if hi is None:
            return {"scale": lo, "bracket": [lo, None], "value_x0": [v_lo, None],
                    "note": f"safe at every scale up to {s_max} (a lower bound)"}
    lo, hi, v_lo, v_hi = bisect_last_true(v_of_scale, lo, hi, v_lo, v_hi, lambda a, b: b - a <= tol * max(b, 1e-3))
    if v_lo is None:
        v_lo = v_of_scale(lo)
    out = {"scale": lo, "bracket": [lo, hi], "value_x0": [float(v_lo), float(v_hi)]}
    if lo == 0.0:
        out["note"] = "unsafe at every scale > 0 tried (the bracket's lower end is 0)"
    return out


def region_payload(error) -> dict:
    """A bound of the study as plain JSON for a unit's parameters (edges on p_x and the boxes
    per region, m and rad); the global box is one region without edges."""
    if isinstance(error, BoxError):
        return {"edges": [], "boxes": [np.asarray(error.bound, float).tolist()]}
    return {"edges": list(error.edges[0]), "boxes": np.asarray(error.boxes, float).tolist()}


def from_payload(payload: dict) -> RegionError:
    """The RegionError on (p_x, theta) of ``region_payload`` (without its guarantee)."""
    return RegionError((0,), [tuple(payload["edges"])], np.asarray(payload["boxes"], float))


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class _Ranges:
    """Per-node control ranges lo, hi (1, *grid.shape, m): what ``outside_failure`` reads of a
    control set."""

    lo: Any
    hi: Any


@functools.lru_cache(maxsize=4)
def _nodes_fns(config, grid_shape):
    v, grid = value_at_x0_nodes_fn(config, grid_shape)
    return v, jax.jit(jax.vmap(v, in_axes=(None, 0))), grid


def _has_period() -> bool:
    return "controller_period" in inspect.signature(verify).parameters


def _verify(config, error, controller_period=None):
    dyn, ctrl, grid, _, x0 = problem(config)
    kwargs = {}
    if controller_period is not None:
        if not _has_period():
            raise ValueError("--controller-period needs verify(controller_period=...) (the sampled-data "
                             "verification), which this version of rovercore does not have")
        kwargs["controller_period"] = float(controller_period)
    ver = verify(dyn, ctrl, on_grid(error, grid.ndim), grid, failure_fn(config), config.horizon,
                 accuracy=config.accuracy, progress=False, **kwargs)
    return ver, x0


def _safe_set(ver, x0) -> dict:
    brt = np.asarray(ver.brt())
    g = ver.grid
    area = float(np.prod(np.asarray(g.hi, float) - np.asarray(g.lo, float)))
    return {"value_x0": float(ver.at(x0)), "safe": bool(float(ver.at(x0)) > 0),
            "safe_fraction": float(1.0 - brt.mean()),
            "safe_area": float((1.0 - brt.mean()) * area),
            "exact": bool(ver.exact), "answer": ver.description["answer"]}


def state_dependent_study(config, samples: ErrorSamples, source: str, run_dir: str | None, timings: dict,
                          design_fn=None, bounds=None):
    """Calibrate, verify, budget, design (and sample) under the per-region bound and the global
    box at the same guarantee. Returns (summary dict, label -> Verification for the figures).

    ``design_fn(bound_payload) -> design dict`` runs the design sweep at one bound (the case's
    parallel units); None skips it. ``bounds``: ``calibrated_bounds(config, samples)`` when
    already computed (else computed here)."""
    with stage(timings, "sd_calibration"):
        region, glob = calibrated_bounds(config, samples) if bounds is None else bounds
    bounds = {"global": glob, "state-dependent": region}
    out = {"error_source": source, "alpha": config.calibration_alpha, "delta": config.calibration_delta,
           "fallback": config.fallback, "partition": {"component": "p_x", "edges_m": list(config.region_edges)},
           "global_box": np.asarray(glob.bound, float).tolist(), "global_guarantee": json.loads(glob.guarantee),
           "region_boxes": np.asarray(region.boxes, float).tolist(),
           "region_guarantee": json.loads(region.guarantee),
           "neighbourhood": "a node's error box is the sup of the bound over the closed box of the grid cells "
                            "touching it (x +- one spacing, cut at the grid's faces)",
           "controller_period_s": config.controller_period}
    verifications = {}
    for name, err in bounds.items():
        res = {}
        with stage(timings, f"sd_verify_{name}"):
            ver, x0 = _verify(config, err)
        verifications[name] = ver
        res.update(_safe_set(ver, x0))
        with stage(timings, f"sd_budget_{name}"):
            v, batched, grid = _nodes_fns(_job(config), tuple(config.grid))
            nb = jnp.asarray(node_boxes(on_grid(err, grid.ndim), grid), jnp.float32)
            gains = jnp.asarray(config.gains, jnp.float32)
            res["value_x0_traced"] = float(v(nb, gains))
            res["budget"] = error_budget(lambda s: float(v(nb * s, gains)))
            res["budget"]["along"] = "the calibrated bound (every region's box) times the scale"
        if config.controller_period is not None:
            with stage(timings, f"sd_sampled_{name}"):
                sver, _ = _verify(config, err, config.controller_period)
            verifications[f"{name}, sampled"] = sver
            res["sampled"] = {"controller_period_s": config.controller_period, **_safe_set(sver, x0)}
        if design_fn is not None:
            with stage(timings, f"sd_design_{name}"):
                res["design"] = design_fn(region_payload(err))
        out[name] = res
    return out, verifications


def _job(config):
    return replace(config, progress=False, scheduler="auto", resume=False)
