"""The ``rovercore`` command line: a thin layer over the case studies' run()."""

from __future__ import annotations

import json
import logging
from typing import Optional

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Verify perception-based controllers with Hamilton-Jacobi reachability.")


def _version(value: bool):
    if value:
        from . import __version__
        typer.echo(f"rovercore {__version__}")
        raise typer.Exit()


@app.callback()
def main(verbose: bool = typer.Option(False, "-v", "--verbose", help="Log what is computed."),
         version: Optional[bool] = typer.Option(None, "--version", callback=_version, is_eager=True,
                                                help="Print the version and exit.")):
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format="%(levelname)s %(message)s")


def _floats(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(s) for s in text.split(","))
    except ValueError:
        raise typer.BadParameter(f"{what} must be {n} comma-separated numbers, got {text!r}")
    if len(vals) != n:
        raise typer.BadParameter(f"{what} must be {n} comma-separated numbers, got {text!r}")
    return vals


@app.command()
def taxinet(bounds: str = typer.Option("1.0,0.05", help="Error bound E_px,E_theta (m, rad)."),
            gains: str = typer.Option("-0.013,-0.44", help="Controller gains a,b."),
            grid: str = typer.Option("101,101", help="Grid: 2 sizes (p_x, theta reduction) or 3 (full 3-D)."),
            accuracy: str = typer.Option("very_high", help="low | medium | high | very_high."),
            as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON.")):
    """Aircraft taxiing: verify the closed loop at an error bound; print V(x0) and the verdict."""
    from .cases import taxinet as case

    try:
        shape = tuple(int(s) for s in grid.split(","))
    except ValueError:
        raise typer.BadParameter(f"grid must be comma-separated integers, got {grid!r}")
    cfg = case.TaxiNetConfig(bound=_floats(bounds, 2, "--bounds"), gains=_floats(gains, 2, "--gains"),
                             grid=shape, accuracy=accuracy, progress=not as_json)
    try:
        result = case.run(cfg)
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2)
    if as_json:
        typer.echo(json.dumps(result, indent=2))
        return
    g = result["grid"]
    typer.echo(f"taxiing closed loop, u = tan({cfg.gains[0]} p_x_hat + {cfg.gains[1]} theta_hat), "
               f"|e| <= ({cfg.bound[0]} m, {cfg.bound[1]} rad), horizon {cfg.horizon} s")
    typer.echo(f"grid {'x'.join(map(str, g['shape']))} ({result['reduction']}), {result['accuracy']} "
               f"({result['scheme']['upwind']} + {result['scheme']['time_integrator']}), exact Hamiltonian "
               "(monotone law, corner errors)")
    verdict = "SAFE" if result["safe"] else "UNSAFE (x0 is in the BRT)"
    typer.echo(f"V(x0 = {tuple(cfg.x0)}) = {result['value_x0']:.4f}  ->  {verdict}")
    typer.echo(f"time {result['timings']['total_s']:.1f} s")


if __name__ == "__main__":  # pragma: no cover
    app()
