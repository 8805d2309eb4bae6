"""The ``rovercore`` command line: a thin layer over the case studies' run().

Each command parses its flags, builds the case's config, calls its ``run`` and prints the
result's ``report_lines()`` (or, with ``--json``, its ``to_json()``)."""

from __future__ import annotations

import functools
import json
import logging
import os
import time
from dataclasses import replace
from typing import Optional

import typer

from . import __version__
from .cases import rover as rover_case
from .cases import set_comparison as set_comparison_case
from .cases import taxinet as taxinet_case
from .cases.refinement_report import parse_factors
from .cases.taxinet import refine as taxinet_refine
from .parallel import UnitFailed
from .programs import default_compilation_cache_dir, persistent_compilation_cache

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Verify perception-based controllers with Hamilton-Jacobi reachability.")


def _version(value: bool):
    if value:
        typer.echo(f"rovercore {__version__}")
        raise typer.Exit()


@app.callback()
def main(verbose: bool = typer.Option(False, "-v", "--verbose", help="Log what is computed."),
         version: Optional[bool] = typer.Option(None, "--version", callback=_version, is_eager=True,
                                                help="Print the version and exit.")):
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("rovercore").setLevel(logging.INFO if verbose else logging.WARNING)


SCHEDULER_HELP = ("Where sweeps, tiles and batches run: auto (DASK_SCHEDULER_ADDRESS if set, else a local "
                  "Dask cluster when a job has many heavy units, in-process otherwise), inprocess, local, or a "
                  "scheduler address such as tcp://host:8786.")
RESUME_HELP = "Reuse the finished units in --out (a run that was stopped part-way) and compute only the rest."
REFINE_HELP = ("Solve again on grids finer by this ratio and its square (three grids: the convergence order), or by "
               "the comma-separated factors given, and classify the states safe / unsafe / unresolved "
               "(docs/concepts/refinement.md).")
REFINE_BAND_HELP = "Refine only boxes around the coarse zero level set (with --refine)."


def _factors(text):
    try:
        return parse_factors(text)
    except ValueError as exc:
        raise typer.BadParameter(str(exc))


def _run_case(run, cfg, out, compile_cache: bool):
    """Run a case study; bad input and failed units become clear errors (exit 2 / 3)."""
    if compile_cache:
        # compiled programs are cached too: a rerun skips most of its XLA compilation
        path = default_compilation_cache_dir()
        if path is not None:
            persistent_compilation_cache(path)
    try:
        return run(cfg, out=out)
    except UnitFailed as exc:
        typer.echo(f"error: {exc}\nthe finished units are in {out}/units; fix the cause and rerun with --resume",
                   err=True)
        raise typer.Exit(3)
    except (ValueError, FileNotFoundError, ImportError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2)


def _out(out, resume, name):
    if resume and not out:
        raise typer.BadParameter("--resume needs --out: the run directory of the run to continue")
    return out or os.path.join("runs", f"{name}-" + time.strftime("%Y%m%d-%H%M%S"))


def _print(result, as_json: bool) -> None:
    """The result's summary as JSON on stdout, or its report lines."""
    if as_json:
        typer.echo(json.dumps(result.to_json(), indent=1, default=str))
        return
    for line in result.report_lines():
        typer.echo(line)


def _out_option(name: str):
    return typer.Option(None, "--out", help=f"Run directory (default runs/{name}-<time>).")


JSON_OPTION = typer.Option(False, "--json",
                           help="Print the summary as JSON on stdout (progress and stage times stay on stderr).")
_COMPILED_WHERE = "compiled ones are kept in ~/.cache/rovercore/xla, or $ROVERCORE_XLA_CACHE"
NO_COMPILE_CACHE_HELP = f"Compile every program afresh ({_COMPILED_WHERE}; 'off' there for never)."
NO_CACHE_HELP = ("Recompute the cached artefacts (MPC table or labels, the NN) and compile every program "
                 f"afresh ({_COMPILED_WHERE}).")


def _floats(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(s) for s in text.split(","))
    except ValueError:
        raise typer.BadParameter(f"{what} must be {n} comma-separated numbers, got {text!r}")
    if len(vals) != n:
        raise typer.BadParameter(f"{what} must be {n} comma-separated numbers, got {text!r}")
    return vals


@app.command()
def taxinet(errors: Optional[str] = typer.Option(None, "--errors", help="CSV of real perception errors."),
            cte_column: str = typer.Option("cte_err_m", help="Crosstrack error column (m)."),
            he_column: str = typer.Option("he_err_deg", help="Heading error column (degrees)."),
            coverages: str = typer.Option("0.5,0.9,0.95,0.99,0.995,0.997,0.999", help="Coverages to verify."),
            bounds: Optional[str] = typer.Option(None, help="Verify one bound E_px,E_theta (m, rad) instead."),
            max_safe_scale: bool = typer.Option(False, "--max-safe-scale",
                                                help="Also find the largest safe multiple of the bound."),
            scale_coverage: float = typer.Option(0.997, help="Coverage whose bound --max-safe-scale scales."),
            he_radians: bool = typer.Option(False, "--he-radians", help="The heading column is in rad, not deg."),
            gains: str = typer.Option("-0.013,-0.44", help="Controller gains a,b."),
            grid: str = typer.Option("101,101", help="Grid: 2 sizes (p_x, theta reduction) or 3 (full 3-D)."),
            accuracy: str = typer.Option("very_high", help="low | medium | high | very_high."),
            design: bool = typer.Option(True, "--design/--no-design", help="Run the robust-design sweep."),
            design_n: str = typer.Option("21,21", help="Design sweep size: number of a values, b values."),
            design_coverage: float = typer.Option(0.997, help="Coverage of the design sweep's error bound."),
            refine: Optional[str] = typer.Option(None, "--refine", help=REFINE_HELP),
            refine_band: bool = typer.Option(False, "--refine-band", help=REFINE_BAND_HELP),
            state_dependent: bool = typer.Option(
                False, "--state-dependent",
                help="Also verify a bound calibrated per region of p_x beside the global box at the same guarantee "
                     "(errors with true states: --state-columns for a CSV, else the synthetic state-dependent mode)."),
            state_columns: Optional[str] = typer.Option(
                None, "--state-columns",
                help="True-state columns CTE,HE of the --errors CSV (m, and the heading column's unit), e.g. "
                     "cte_true_m,he_true_deg; implies --state-dependent."),
            region_edges: str = typer.Option("-8,8", "--region-edges",
                                             help="Interior edges (m) of the p_x regions, comma-separated."),
            alpha: float = typer.Option(0.05, "--alpha", help="Calibration level: coverage >= 1 - alpha."),
            delta: str = typer.Option("0.01", "--delta",
                                      help="PAC confidence 1 - delta over the calibration set; 'none' for split "
                                           "conformal."),
            fallback: str = typer.Option("global", "--fallback",
                                         help="A region with too few samples: global (the global box, recorded as "
                                              "such) or error."),
            controller_period: Optional[float] = typer.Option(
                None, "--controller-period",
                help="Camera period (s), e.g. 0.05 for 20 Hz: the state-dependent study also verifies the sampled-data "
                     "loop (zero-order hold) to show the cost of sampling."),
            quick: bool = typer.Option(False, "--quick", help="Coarser grids and a smaller sweep."),
            out: Optional[str] = _out_option("taxinet"),
            scheduler: str = typer.Option("auto", "--scheduler", envvar="ROVERCORE_SCHEDULER", help=SCHEDULER_HELP),
            resume: bool = typer.Option(False, "--resume", help=RESUME_HELP),
            no_cache: bool = typer.Option(False, "--no-cache", help=NO_COMPILE_CACHE_HELP),
            as_json: bool = JSON_OPTION):
    """Aircraft taxiing (TaxiNet): verification across error coverage, error budget, robust design."""

    try:
        shape = tuple(int(s) for s in grid.split(","))
        covs = tuple(float(c) for c in coverages.split(","))
    except ValueError:
        raise typer.BadParameter("grid must be integers and coverages numbers, comma-separated")
    cols = tuple(c.strip() for c in state_columns.split(",")) if state_columns else None
    if cols is not None and len(cols) != 2:
        raise typer.BadParameter(f"--state-columns must be 2 comma-separated column names (crosstrack, heading), got "
                                 f"{state_columns!r}")
    if cols is not None and not errors:
        raise typer.BadParameter("--state-columns names columns of the --errors CSV: give --errors as well")
    state_dependent = state_dependent or cols is not None
    if controller_period is not None and not state_dependent:
        raise typer.BadParameter("--controller-period compares the sampled and the continuous loop in the "
                                 "state-dependent study: add --state-dependent")
    try:
        edges = tuple(float(v) for v in region_edges.split(",")) if region_edges.strip() else ()
        delta_v = None if delta.strip().lower() == "none" else float(delta)
    except ValueError:
        raise typer.BadParameter(f"--region-edges must be numbers and --delta a number or 'none', got "
                                 f"{region_edges!r} and {delta!r}")
    if fallback not in ("global", "error"):
        raise typer.BadParameter(f"--fallback must be global or error, got {fallback!r}")
    cfg = taxinet_case.TaxiNetConfig(gains=_floats(gains, 2, "--gains"), grid=shape, accuracy=accuracy,
                                     errors_csv=errors, cte_column=cte_column, he_column=he_column, coverages=covs,
                                     bound=_floats(bounds, 2, "--bounds") if bounds else None,
                                     max_safe_scale=max_safe_scale, scale_coverage=scale_coverage,
                                     he_in_degrees=not he_radians, design=design,
                                     design_n=tuple(int(v) for v in _floats(design_n, 2, "--design-n")),
                                     design_coverage=design_coverage, scheduler=scheduler, resume=resume,
                                     state_dependent=state_dependent, state_columns=cols, region_edges=edges,
                                     calibration_alpha=alpha, calibration_delta=delta_v, fallback=fallback,
                                     controller_period=controller_period)
    if quick:
        cfg = taxinet_case.quick(cfg)
    factors = _factors(refine)
    out = _out(out, resume, "taxinet")
    run = functools.partial(taxinet_refine.run, factors=factors, band=refine_band) if factors else taxinet_case.run
    _print(_run_case(run, cfg, out, compile_cache=not no_cache), as_json)


@app.command()
def rover(quick: bool = typer.Option(False, "--quick", help="Coarser grid, fewer samples, short training."),
          no_cache: bool = typer.Option(False, "--no-cache", help=NO_CACHE_HELP),
          out: Optional[str] = _out_option("rover"),
          scheduler: str = typer.Option("auto", "--scheduler", envvar="ROVERCORE_SCHEDULER", help=SCHEDULER_HELP),
          resume: bool = typer.Option(False, "--resume", help=RESUME_HELP),
          mc_samples: Optional[int] = typer.Option(None, "--mc-samples", min=1,
                                                   help="Monte Carlo rollouts per state (default 10^4; --quick 100)."),
          mc_states: Optional[int] = typer.Option(None, "--mc-states", min=2,
                                                  help="Monte Carlo states per axis of the theta = 0 slice "
                                                       "(default 100; --quick 12)."),
          refine: Optional[str] = typer.Option(None, "--refine", help=REFINE_HELP + " The MPC's longest-horizon BRT."),
          refine_band: bool = typer.Option(False, "--refine-band", help=REFINE_BAND_HELP),
          as_json: bool = JSON_OPTION):
    """Rover in the dark: MPC and NN BRTs for T = 1..5 s, Monte Carlo and adversarial baselines,
    counterexamples, the lights policy."""
    cfg = rover_case.RoverConfig(cache_dir=None if no_cache else "runs/cache", scheduler=scheduler, resume=resume)
    if quick:
        cfg = rover_case.quick(cfg)
    if mc_samples is not None:
        cfg = replace(cfg, mc_samples=mc_samples)
    if mc_states is not None:
        cfg = replace(cfg, mc_states=mc_states)
    factors = _factors(refine)
    if factors:
        cfg = replace(cfg, refine=factors, refine_band=refine_band)
    out = _out(out, resume, "rover")
    _print(_run_case(rover_case.run, cfg, out, compile_cache=not no_cache), as_json)


@app.command()
def compare(quick: bool = typer.Option(False, "--quick", help="Coarser grid, fewer labels, fewer immrax boxes."),
            no_cache: bool = typer.Option(False, "--no-cache", help=NO_CACHE_HELP),
            horizons: Optional[str] = typer.Option(None, "--horizons", help="Comma-separated horizons T (s)."),
            out: Optional[str] = _out_option("compare"),
            as_json: bool = JSON_OPTION):
    """HJ verification vs set-based verification (immrax) on one network: the paper's appendix table."""
    cfg = set_comparison_case.SetComparisonConfig(cache_dir=None if no_cache else "runs/cache")
    if quick:
        cfg = set_comparison_case.quick(cfg)
    if horizons:
        try:
            cfg = replace(cfg, horizons=tuple(float(h) for h in horizons.split(",")))
        except ValueError:
            raise typer.BadParameter(f"--horizons must be comma-separated numbers, got {horizons!r}")
    out = _out(out, False, "compare")
    _print(_run_case(set_comparison_case.run, cfg, out, compile_cache=not no_cache), as_json)


if __name__ == "__main__":  # pragma: no cover
    app()
