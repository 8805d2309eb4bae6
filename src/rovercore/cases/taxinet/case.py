"""Aircraft taxiing with TaxiNet perception (paper section 6.1, "Aircraft Taxiing").

State (p_x [m] crosstrack, p_y [m] downtrack, theta [rad] heading error), v = 5 m/s;
controller u = tan(phi), phi = clip(a p_x_hat + b theta_hat, -phi_max, phi_max) with
a = -0.013, b = -0.44: monotone in each estimate, so the control set is exact (corner
errors) and so is the Hamiltonian. Failure |p_x| >= 10 m, x0 = (0, 100, 0), 20 s.

The steering-angle limit phi_max (default 60 deg) never binds for the paper's gains
and error bounds; it keeps tan on one branch for the large gains of the design sweep.

By default the solve is the exact 2-D reduction on (p_x, theta): nothing depends on
p_y, so V is constant along p_y (away from the p_y boundary of a 3-D grid).

Errors: real ones from a CSV (crosstrack in m, heading in degrees, converted to rad)
or a seeded *synthetic* TaxiNet-like generator (see ``synthetic_errors``). With
``state_dependent`` the errors come with their true states (the CSV's true-state columns, or
``state.synthetic_state_errors``) and the study also verifies a bound calibrated per region of
p_x beside the global calibrated box at the same guarantee (``state.state_dependent_study``).
"""

from __future__ import annotations

import functools
import math
import os
import time
from dataclasses import dataclass, replace

import jax
import jax.numpy as jnp
import numpy as np

from ... import parallel
from ..._util import stage, write_json
from ...closed_loop import closed_loop_hamiltonian
from ...hj.solve import SolverSettings, solve_values
from ...parallel import Unit
from ...perception import BoxError, ErrorSamples
from ...rollout import confirm, rollout
from ...verification import from_arrays, max_safe_scale, outside_failure, to_arrays, verify
from . import report, state
from .model import failure_fn, problem, taxi_law, taxi_law_2d
from .result import OUTSIDE, CoverageStudy, TaxiNetResult

__all__ = ["TaxiNetConfig", "TaxiNetResult", "CoverageStudy", "run", "quick", "taxi_law", "taxi_law_2d", "problem",
           "failure_fn", "error_box", "value_at_x0_fn", "synthetic_errors", "load_errors", "max_safe_coverage",
           "verify_given_bound", "coverage_sweep", "largest_safe_coverage", "coverage_unit", "design_unit",
           "design_units", "design_sweep", "design_trajectories", "write_run", "OUTSIDE"]

DEG = math.pi / 180.0
"""One degree in radians."""

# The grid's heading (and crosstrack) range is a truncation, not part of the problem: the
# loop can turn past it, and what it does there is not modelled. So every solve here
# (verify, max_safe_scale, the design sweep's own solves) counts leaving the grid as
# failure, verify()'s sound default (``result.OUTSIDE`` says so in the summary).


@dataclass(frozen=True)
class TaxiNetConfig:
    """The paper's taxiing setup (units: m, rad, s) and what to compute."""

    v: float = 5.0
    gains: tuple[float, float] = (-0.013, -0.44)
    phi_max: float = 60 * DEG
    x0: tuple[float, float, float] = (0.0, 100.0, 0.0)
    horizon: float = 20.0
    half_width: float = 10.0  # failure |p_x| >= half_width
    lo: tuple[float, float, float] = (-11.0, 100.0, -0.49)
    hi: tuple[float, float, float] = (11.0, 250.0, 0.49)
    grid: tuple[int, ...] = (101, 101)  # 2 entries: (p_x, theta) reduction; 3: full 3-D
    accuracy: str = "very_high"
    # perception errors
    errors_csv: str | None = None
    cte_column: str = "cte_err_m"
    he_column: str = "he_err_deg"
    he_in_degrees: bool = True
    synthetic_samples: int = 20000
    seed: int = 0
    coverages: tuple[float, ...] = (0.5, 0.9, 0.95, 0.99, 0.995, 0.997, 0.999)
    bound: tuple[float, float] | None = None  # verify this bound (m, rad) instead of coverages
    max_safe_scale: bool = False
    scale_coverage: float = 0.997
    # robust design
    design: bool = True
    design_a: tuple[float, float] = (-0.06, 0.0)
    design_b: tuple[float, float] = (-1.2, 0.0)
    design_n: tuple[int, int] = (21, 21)
    design_coverage: float = 0.997
    design_grid: tuple[int, int] = (61, 61)
    # state-dependent bound (calibrated per region of p_x, beside the global box at the same
    # guarantee): true-state columns of the CSV (crosstrack m, heading in the heading column's
    # unit), the partition's interior edges on p_x (m), the calibration's alpha and delta (None:
    # split conformal), what a region with too few samples gets ("global" or "error"), and the
    # camera's period (s) for the sampled-data verification (None: the continuous loop only)
    state_dependent: bool = False
    state_columns: tuple[str, str] | None = None
    region_edges: tuple[float, ...] = (-8.0, 8.0)
    calibration_alpha: float = 0.05
    calibration_delta: float | None = 0.01
    fallback: str = "global"
    controller_period: float | None = None
    # where the sweeps run (rovercore.parallel): "auto", "inprocess", "local" or an address
    scheduler: str = "auto"
    resume: bool = False  # reuse the finished units in the run directory
    progress: bool = True


def quick(config: TaxiNetConfig) -> TaxiNetConfig:
    """A coarser, faster variant for smoke runs."""
    return replace(config, grid=(61, 61), design_n=(9, 9), design_grid=(41, 41), synthetic_samples=5000)


# ------------------------------------------------------------------ the problem
def error_box(config: TaxiNetConfig, ndim: int, bound=None) -> BoxError:
    """The error box of ``bound`` (e_px m, e_theta rad; default ``config.bound``) on a grid of
    ``ndim`` 2 (p_x, theta) or 3 (p_x, p_y, theta; p_y is perceived exactly)."""
    e_px, e_th = config.bound if bound is None else bound
    return BoxError([e_px, e_th] if ndim == 2 else [e_px, 0.0, e_th])


def value_at_x0_fn(config: TaxiNetConfig, grid_shape=None):
    """A jitted (bound (2,), gains (2,)) -> V(x0): bound and gains traced, one compile.

    Leaving the grid counts as failure, as in verify()'s default (the theta range is a
    truncation, not part of the problem): the boundary nodes where the loop can flow out
    are marked with the traced gains' corner range over the traced bound
    (``verification.outside_failure``)."""
    dyn, ctrl, grid, failure, x0 = problem(config, grid_shape=grid_shape)
    settings = SolverSettings.with_accuracy(config.accuracy)
    l = jnp.asarray(failure, jnp.float32)
    times = jnp.asarray([0.0, -config.horizon], jnp.float32)
    x0_f32 = jnp.asarray(x0, jnp.float32)
    ndim = grid.ndim

    @jax.jit
    def v(bound, gains):
        ebar = jnp.stack([bound[0], bound[1]]) if ndim == 2 else jnp.stack([bound[0], 0.0 * bound[0], bound[1]])
        controller = ctrl.with_params(jnp.stack([gains[0], gains[1], jnp.float32(config.phi_max)]))
        ham = closed_loop_hamiltonian(dyn, config.horizon, controller=controller, error=BoxError(ebar), n=ndim)
        # the bound is constant in time and the dynamics time-invariant: one time suffices
        l_marked, failure_boundary = outside_failure(dyn, grid, l, [0.0], controller=controller,
                                                      ebar=ebar)
        vals, _ = solve_values(settings, grid, ham, l_marked, times, failure_boundary=failure_boundary)
        return grid.interpolate(vals[-1], x0_f32, out_of_bounds="nan")

    return v


# ------------------------------------------------------------------ errors
def synthetic_errors(n: int = 20000, seed: int = 0) -> np.ndarray:
    """Seeded synthetic TaxiNet-like perception errors (N, 2): (crosstrack m, heading rad).

    Distribution (SYNTHETIC, calibrated to the published TinyTaxiNet statistics of
    shared/data/taxinet/README.md): the true crosstrack position is N(0, 2.5 m) clipped
    to +-10 m (aircraft mostly near the centreline). Near the centre (|cte| < 8 m) the
    errors are Gaussian with mean 0.09 m / 1.07 deg and standard deviations 1.68 m /
    3.16 deg; off-centre (|cte| >= 8 m) they are heavier-tailed, Student-t with 5
    degrees of freedom and standard deviations 3.5 m / 9 deg, as seen in other runs.
    With these errors the default controller's largest safe coverage is about 0.99;
    the paper's 0.9968 comes from its full real data set.
    """
    rng = np.random.default_rng(seed)
    cte = np.clip(rng.normal(0.0, 2.5, n), -10, 10)
    return state.errors_given_cte(rng, cte)


def load_errors(config: TaxiNetConfig) -> tuple[ErrorSamples, str]:
    """(samples in (m, rad), a label saying whether they are real or synthetic); with
    ``state_dependent`` or ``state_columns`` the samples carry their true states
    (``state.load_state_errors``)."""
    if config.state_dependent or config.state_columns:
        return state.load_state_errors(config)
    if config.errors_csv:
        scale = [1.0, DEG if config.he_in_degrees else 1.0]
        s = ErrorSamples.from_csv(config.errors_csv, [config.cte_column, config.he_column], scale=scale)
        return s, f"real: {os.path.basename(config.errors_csv)} ({len(s.errors)} samples)"
    return (ErrorSamples(synthetic_errors(config.synthetic_samples, config.seed)),
            f"SYNTHETIC TaxiNet-like errors ({config.synthetic_samples} samples, seed {config.seed})")


# ------------------------------------------------------------------ the study
def max_safe_coverage(samples: ErrorSamples, v_of_bound, lo: float, hi: float, tol: float = 1e-4):
    """Bisection for the largest coverage in [lo, hi] at which V(x0) > 0 (lo safe, hi unsafe)."""
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if v_of_bound(samples.bound(mid)) > 0:
            lo = mid
        else:
            hi = mid
    return lo, hi


def verify_given_bound(config: TaxiNetConfig, timings: dict):
    """Verify ``config.bound`` (m, rad) on the config's grid, and with ``config.max_safe_scale``
    find the largest safe multiple of it. Returns (Verification, V(x0) in m, max-safe-scale
    result or None)."""
    dyn, ctrl, grid, _, x0 = problem(config)
    with stage(timings, "verify"):
        ver = verify(dyn, ctrl, error_box(config, grid.ndim), grid, failure_fn(config), config.horizon,
                     accuracy=config.accuracy, progress=config.progress)
        value = float(ver.at(x0))
    scale = None
    if config.max_safe_scale:
        with stage(timings, "max_safe_scale"):
            scale = _scale(config, config.bound)
    return ver, value, scale


def coverage_sweep(config: TaxiNetConfig, samples: ErrorSamples, run_dir: str | None):
    """Verify the bound of each coverage of ``config.coverages`` (one unit each,
    ``parallel.run_units``). Returns (coverages increasing, bounds [e_px (m), e_theta (rad)] per
    coverage, coverage -> Verification, the units' report)."""
    coverages = sorted(config.coverages)
    bounds = [samples.bound(c) for c in coverages]
    job = _job_config(config)
    units = [Unit(f"coverage-{c:g}", {"config": job, "bound": [float(v) for v in b]})
             for c, b in zip(coverages, bounds)]
    res = parallel.run_units(coverage_unit, units, run_dir, key=parallel.job_key("taxinet-coverage", job),
                             scheduler=config.scheduler, resume=config.resume, min_cluster_units=8,
                             progress=config.progress, desc="coverages")
    res.raise_failed()
    verifications = {c: from_arrays(res.results[f"coverage-{c:g}"]) for c in coverages}
    return coverages, [[float(b[0]), float(b[1])] for b in bounds], verifications, res.report()


def largest_safe_coverage(config: TaxiNetConfig, samples: ErrorSamples, coverages: list[float],
                          safe: list[bool], units: dict) -> CoverageStudy:
    """The largest safe coverage: bisected (``max_safe_coverage``) between the last safe and the
    first unsafe of the verified ``coverages``, or noted when all or none are safe."""
    if all(safe):
        return CoverageStudy(coverages, units, coverages[-1], note="safe at every listed coverage (lower bound)")
    if not safe[0]:
        return CoverageStudy(coverages, units, None, note="unsafe already at the smallest listed coverage")
    v_fn = value_at_x0_fn(config)
    gains = jnp.asarray(config.gains, jnp.float32)
    k = safe.index(False)
    lo, hi = max_safe_coverage(samples, lambda b: float(v_fn(jnp.asarray(b, jnp.float32), gains)),
                               coverages[k - 1], coverages[k])
    return CoverageStudy(coverages, units, lo, bracket=[lo, hi])


def _answer(verifications: dict) -> tuple[bool, str]:
    """(every verification exact, their distinct answers joined). The label is the
    verifications' own (verify() checks the declared monotonicity on the grid's boxes and
    labels a refuted law conservative), never assumed by the case."""
    labels = [v.exact for v in verifications.values()]
    answer = ("; ".join(dict.fromkeys(v.description["answer"] for v in verifications.values()))
              if verifications else "no verification run")
    return bool(labels) and all(labels), answer


def run(config: TaxiNetConfig = TaxiNetConfig(), out: str | None = None) -> TaxiNetResult:
    """Run the taxiing study; write a run directory when ``out`` is given (``write_run``)."""
    timings = {}
    t_all = time.perf_counter()
    _, _, grid, _, x0 = problem(config)
    samples, coverage, scale, sd_bounds = None, None, None, None
    if config.state_dependent and config.bound is not None:
        raise ValueError("--state-dependent calibrates a bound from errors: it cannot be combined with --bounds")
    if config.bound is not None:
        ver, value, scale = verify_given_bound(config, timings)
        verifications = {"bound": ver}
        source, bounds, values = "given bound", [list(config.bound)], [value]
    else:
        with stage(timings, "coverages"):
            samples, source = load_errors(config)
            # calibrated before the sweeps: too few samples or a bad partition fails at once
            sd_bounds = state.calibrated_bounds(config, samples) if config.state_dependent else None
            coverages, bounds, verifications, units = coverage_sweep(config, samples, out)
            values = [float(verifications[c].at(x0)) for c in coverages]
        with stage(timings, "max_safe_coverage"):
            coverage = largest_safe_coverage(config, samples, coverages, [v > 0 for v in values], units)
        if config.max_safe_scale:
            with stage(timings, "max_safe_scale"):
                scale = _scale(config, samples.bound(config.scale_coverage))
                scale["coverage"] = config.scale_coverage
    exact, answer = _answer(verifications)
    sd, sd_verifications = None, {}
    if config.state_dependent:
        def sd_design(payload):
            sup = np.asarray(payload["boxes"], float).reshape(-1, 2).max(0)
            d = design_sweep(config, sup, out, region=payload)
            # the bound is the calibrated one, not the coverage quantile of the main sweep
            d["coverage"] = f"calibrated (alpha {config.calibration_alpha}, delta {config.calibration_delta})"
            return d

        sd, sd_verifications = state.state_dependent_study(config, samples, source, out, timings,
                                                           design_fn=sd_design if config.design else None,
                                                           bounds=sd_bounds)
    design, trajectories = None, None
    if config.design:
        design_bound = (samples.bound(config.design_coverage) if samples is not None else np.asarray(config.bound))
        with stage(timings, "design"):
            design = design_sweep(config, design_bound, out)
        with stage(timings, "trajectories"):
            trajectories = design_trajectories(config, design, design_bound)
    timings["total_s"] = time.perf_counter() - t_all
    result = TaxiNetResult(config=config, grid=grid.describe(),
                           reduction="2-D (p_x, theta): nothing depends on p_y" if grid.ndim == 2 else "full 3-D",
                           error_source=source, bounds=bounds, value_x0=values, safe=[v > 0 for v in values],
                           coverage=coverage, max_safe_scale=scale, exact=exact, answer=answer, design=design,
                           trajectories=trajectories, timings=timings, verifications=verifications,
                           state_dependent=sd, sd_verifications=sd_verifications)
    if out is not None:
        result = write_run(out, result, samples, x0)
    return result


def _scale(config: TaxiNetConfig, bound) -> dict:
    """``max_safe_scale`` of the bound (e_px m, e_theta rad) at x0, recording the bound."""
    dyn, ctrl, grid, _, x0 = problem(config)
    res = max_safe_scale(dyn, ctrl, error_box(config, grid.ndim, bound), grid, failure_fn(config), config.horizon,
                         x0, accuracy=config.accuracy)
    res["along_bound"] = [float(bound[0]), float(bound[1])]
    return res


def _job_config(config: TaxiNetConfig) -> TaxiNetConfig:
    """The config without what does not change results (so unit keys and caches agree)."""
    return replace(config, progress=False, scheduler="auto", resume=False)


@functools.lru_cache(maxsize=4)
def _design_fns(config: TaxiNetConfig):
    """Per process (a Dask worker compiles once): V(x0) of one gain pair and of a batch."""
    v_fn = value_at_x0_fn(config, grid_shape=config.design_grid)
    return v_fn, jax.jit(jax.vmap(v_fn, in_axes=(None, 0)))


def design_unit(config: TaxiNetConfig, bound, gains, region: dict | None = None) -> dict:
    """One unit of the design sweep: V(x0) for gains (G, 2) at one error bound (2,), or with
    ``region`` (``state.region_payload``) at that bound's per-node boxes on the design grid."""
    g = np.asarray(gains, np.float32).reshape(-1, 2)
    if not np.all(np.isfinite(g)):
        raise ValueError(f"controller gains must be finite, got {g.tolist()}")
    if region is not None:
        _, batched, grid = state._nodes_fns(_job_config(config), tuple(config.design_grid))
        nb = jnp.asarray(state.node_boxes(state.from_payload(region), grid), jnp.float32)
        return {"value_x0": np.asarray(batched(nb, jnp.asarray(g)))}
    _, batched = _design_fns(_job_config(config))
    return {"value_x0": np.asarray(batched(jnp.asarray(bound, jnp.float32), jnp.asarray(g)))}


def coverage_unit(config: TaxiNetConfig, bound) -> dict:
    """One unit of the coverage sweep: the verification at one error bound (e_px m, e_theta
    rad), as arrays (``verification.to_arrays``)."""
    dyn, ctrl, grid, _, _ = problem(config)
    return to_arrays(verify(dyn, ctrl, error_box(config, grid.ndim, bound), grid, failure_fn(config),
                            config.horizon, accuracy=config.accuracy, progress=False))


def design_units(config: TaxiNetConfig, bound, region: dict | None = None):
    """The sweep's units: one per value of a (all b values batched in it); ``region`` as in
    ``design_unit``."""
    a_vals = np.linspace(*config.design_a, config.design_n[0])
    b_vals = np.linspace(*config.design_b, config.design_n[1])
    job = _job_config(config)
    extra = {} if region is None else {"region": region}
    units = [Unit(f"design-a{i:03d}", {"config": job, "bound": [float(v) for v in bound],
                                       "gains": [[float(a), float(b)] for b in b_vals], **extra})
             for i, a in enumerate(a_vals)]
    return a_vals, b_vals, units


def design_sweep(config: TaxiNetConfig, bound, run_dir: str | None = None, region: dict | None = None) -> dict:
    """V(x0) over the (a, b) grid at one bound, unit by unit (rovercore.parallel); with
    ``region`` (``state.region_payload``) at that bound's per-node boxes (``bound`` is then its
    global sup, for the record)."""
    a_vals, b_vals, units = design_units(config, bound, region)
    key = parallel.job_key("taxinet-design", _job_config(config), list(map(float, bound)),
                           *([] if region is None else [region]))
    res = parallel.run_units(design_unit, units, run_dir, key=key, scheduler=config.scheduler, resume=config.resume,
                             progress=config.progress, desc="design sweep")
    res.raise_failed()
    out = np.concatenate([res.results[u.name]["value_x0"] for u in units])
    if region is None:
        v_fn = _design_fns(_job_config(config))[0]
        bound_f32 = jnp.asarray(bound, jnp.float32)
    else:
        v_nodes, _, dgrid = state._nodes_fns(_job_config(config), tuple(config.design_grid))
        v_fn = functools.partial(lambda nb, b, g: v_nodes(nb, g), jnp.asarray(
            state.node_boxes(state.from_payload(region), dgrid), jnp.float32))
        bound_f32 = None
    V = out.reshape(len(a_vals), len(b_vals))
    # A zero gain ignores that estimate; (0, 0) is open loop and "safe" from the aligned
    # x0 only because nothing ever turns it. The safest controller is chosen among
    # those that feed back both estimates.
    feedback = (a_vals[:, None] != 0) & (b_vals[None, :] != 0)
    i, j = np.unravel_index(np.nanargmax(np.where(feedback, V, -np.inf)), V.shape)
    v_orig = float(v_fn(bound_f32, jnp.asarray(config.gains, jnp.float32)))
    best = {"a": float(a_vals[i]), "b": float(b_vals[j]), "value_x0": float(V[i, j])}
    if not V[i, j] > 0:
        best["note"] = "no feedback controller of the sweep is safe at this bound (the largest V(x0) is <= 0)"
    return {"a": a_vals.tolist(), "b": b_vals.tolist(), "value_x0": V.tolist(), "bound": [float(x) for x in bound],
            "coverage": config.design_coverage, "grid": list(config.design_grid), "outside": OUTSIDE,
            "best": best,
            "best_rule": "largest V(x0) among controllers with a != 0 and b != 0 (zero gains ignore an "
                         "estimate; (0, 0) is open loop)",
            "original": {"a": config.gains[0], "b": config.gains[1], "value_x0": v_orig},
            **({} if region is None else {"region": region}), "units": res.report()}


def design_trajectories(config: TaxiNetConfig, design: dict, bound) -> dict:
    """Worst-case true and perceived trajectories from x0 (t in s, positions in m, headings in
    rad) for four controllers: the original, the design's safest, a high crosstrack gain and a
    high heading gain, each with its V(x0) and whether it leaves the runway or the grid."""
    a_hi = float(min(design["a"]))  # most negative: the highest crosstrack gain
    b_hi = float(min(design["b"]))
    picks = {"original": tuple(config.gains), "safest": (design["best"]["a"], design["best"]["b"]),
             "high crosstrack gain": (a_hi, config.gains[1]), "high heading gain": (config.gains[0], b_hi)}
    out = {}
    for name, g in picks.items():
        cfg = replace(config, gains=g, grid=config.design_grid)
        dyn, ctrl, grid, failure, x0 = problem(cfg)
        ver = verify(dyn, ctrl, error_box(cfg, 2, bound), grid, failure_fn(cfg), cfg.horizon,
                     accuracy=cfg.accuracy, progress=False)
        r = rollout(dyn, ctrl, error_box(cfg, 2, bound), failure_fn(cfg), x0, cfg.horizon, policy="worst",
                    verification=ver, dt=0.02)
        # leaving the runway counts when the independent replay confirms it (rovercore.replay)
        r = confirm(r, dyn, ctrl, error_box(cfg, 2, bound), failure_fn(cfg), dt=0.02)
        # p_y does not feed back: integrate it along the reduced trajectory
        py = config.x0[1] + np.concatenate([[0.0], np.cumsum(config.v * np.cos(r.x[:-1, 1]) * 0.02)])
        py_hat = py[:-1]
        out[name] = {"a": g[0], "b": g[1], "value_x0": float(ver.at(x0)),
                     "leaves_runway": bool(r.collided and r.confirmed), "replay_min_l": r.replay_min_l,
                     # the worst-case rollout can turn past the grid's heading range, which the
                     # verification counts as failure (the rollout itself checks the runway only)
                     "leaves_grid": bool(not np.all(np.asarray(grid.in_domain(jnp.asarray(r.x, jnp.float32))))),
                     "t": r.times.tolist(), "px": r.x[:, 0].tolist(), "py": py.tolist(),
                     "px_hat": r.x_hat[:, 0].tolist(), "py_hat": py_hat.tolist(),
                     "theta": r.x[:, 1].tolist(), "theta_hat": r.x_hat[:, 1].tolist()}
    return out


# ------------------------------------------------------------------ outputs
def _default(o):
    """JSON for numpy scalars and arrays; ``str`` for anything else JSON does not know."""
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.bool_):
        return bool(o)
    return str(o)


def write_run(out: str, result: TaxiNetResult, samples: ErrorSamples | None, x0) -> TaxiNetResult:
    """Write the run directory: one netCDF per verification, the figures, report.html and
    summary.json. Returns the result with the files recorded and ``report_s`` timed."""
    t0 = time.perf_counter()
    os.makedirs(out, exist_ok=True)
    saved = {}
    for label, ver in result.verifications.items():
        name = f"verification_cov{label}.nc" if label != "bound" else "verification_bound.nc"
        saved[str(label)] = os.path.basename(ver.save(os.path.join(out, name)))
    for label, ver in result.sd_verifications.items():
        name = "verification_sd_" + label.replace(", ", "_").replace("-", "_") + ".nc"
        saved["state_dependent: " + label] = os.path.basename(ver.save(os.path.join(out, name)))
    result = replace(result, saved=saved)
    result = replace(result, figures=report.figures(out, result.config, result.to_json(), result.verifications,
                                                    samples, x0, result.sd_verifications))
    result = replace(result, report=report.html(out, result.config, result.to_json()))
    result = replace(result, timings={**result.timings, "report_s": time.perf_counter() - t0}, run_dir=out)
    write_json(os.path.join(out, "summary.json"), result.to_json(), default=_default)
    return result
