"""The taxiing study's typed result: V(x0) per error bound, the largest safe coverage and
scale, the design sweep, and their JSON and text forms."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Mapping

__all__ = ["TaxiNetResult", "CoverageStudy", "OUTSIDE", "COVERAGE_DEFINITION", "state_lines"]

OUTSIDE = ("failure: leaving the grid (heading beyond its theta range, crosstrack beyond its p_x range) counts as "
           "failure, in every solve of the study (the range is a truncation of the problem, not one of its rules)")
"""How every solve of the study treats leaving the grid (verify()'s default, outside="failure")."""

COVERAGE_DEFINITION = "componentwise: smallest b_i with P(|e_i| <= b_i) >= coverage"
"""How an error bound is read off the samples at a coverage (``ErrorSamples.bound``)."""


@dataclass(frozen=True)
class CoverageStudy:
    """The coverage sweep: which coverages were verified and the largest safe one.

    Attributes:
        coverages: the verified coverages, increasing (probabilities in [0, 1]).
        units: ``parallel.run_units``' report of the sweep's units.
        max_safe_coverage: the largest safe coverage found (bisected between the last safe
            and the first unsafe listed one), the largest listed one when all are safe, None
            when even the smallest is unsafe.
        note: why there is no bisection (all safe / none safe), or None.
        bracket: [safe, unsafe] coverages the bisection ended with, or None.
    """

    coverages: list[float]
    units: dict
    max_safe_coverage: float | None
    note: str | None = None
    bracket: list[float] | None = None


@dataclass(frozen=True)
class TaxiNetResult:
    """What ``taxinet.run`` computed. Values V(x0) in m (the failure margin 10 - |p_x|).

    Attributes:
        config: the ``TaxiNetConfig`` that was run.
        grid: ``Grid.describe()`` of the verification grid; reduction: which state it solves on.
        error_source: where the errors came from (real CSV, synthetic, or a given bound).
        bounds: per verified bound [e_px (m), e_theta (rad)].
        value_x0: per bound V(x0); safe: per bound V(x0) > 0.
        coverage: the coverage sweep, or None when one bound was given (``config.bound``).
        max_safe_scale: ``verification.max_safe_scale``'s result along a bound, or None.
        exact: every verification is labelled exact; answer: their labels, joined.
        design: the robust-design sweep (gains a, b, V(x0) over them, the safest), or None.
        trajectories: the worst-case rollouts of four controllers from x0, or None.
        timings: stage -> seconds.
        saved, figures, report: the run directory's verification files (label -> file name),
            figure file names and report file name, or None without a run directory.
        run_dir: the run directory written, or None.
        verifications: label (coverage or "bound") -> Verification; not part of the JSON.
        state_dependent: with ``config.state_dependent``, the study under the bound calibrated
            per region of p_x beside the global calibrated box at the same guarantee
            (``state.state_dependent_study``: per bound V(x0), the safe set's fraction and area on
            the (p_x, theta) grid, the error budget, the design sweep, the sampled-data loop), or
            None.
        sd_verifications: "global" / "state-dependent" (and ", sampled") -> Verification; not
            part of the JSON.
    """

    config: Any
    grid: dict
    reduction: str
    error_source: str
    bounds: list[list[float]]
    value_x0: list[float]
    safe: list[bool]
    coverage: CoverageStudy | None
    max_safe_scale: dict | None
    exact: bool
    answer: str
    design: dict | None
    trajectories: dict | None
    timings: dict[str, float]
    saved: dict[str, str] | None = None
    figures: list[str] | None = None
    report: str | None = None
    run_dir: str | None = None
    verifications: Mapping = field(default_factory=dict, repr=False, compare=False)
    state_dependent: dict | None = None
    sd_verifications: Mapping = field(default_factory=dict, repr=False, compare=False)

    @property
    def max_safe_coverage(self) -> float | None:
        """The largest safe coverage, or None (no coverage sweep, or unsafe at every coverage)."""
        return None if self.coverage is None else self.coverage.max_safe_coverage

    def to_json(self) -> dict:
        """The summary (summary.json): plain JSON types where the parts are."""
        cfg = self.config
        summary = {"x0": list(cfg.x0), "gains": list(cfg.gains), "grid": self.grid, "reduction": self.reduction,
                   "accuracy": cfg.accuracy, "horizon_s": cfg.horizon, "outside": OUTSIDE}
        cov = self.coverage
        if cov is None:
            summary.update({"bounds": self.bounds, "value_x0": self.value_x0, "safe": self.safe,
                            "error_source": self.error_source})
        else:
            summary.update({"error_source": self.error_source, "coverages": cov.coverages,
                            "coverage_definition": COVERAGE_DEFINITION, "bounds": self.bounds,
                            "coverage_units": cov.units, "value_x0": self.value_x0, "safe": self.safe,
                            "max_safe_coverage": cov.max_safe_coverage})
            if cov.note is not None:
                summary["max_safe_coverage_note"] = cov.note
            if cov.bracket is not None:
                summary["max_safe_coverage_bracket"] = cov.bracket
        if self.max_safe_scale is not None:
            summary["max_safe_scale"] = self.max_safe_scale
        summary["exact"] = self.exact
        summary["answer"] = self.answer
        if self.design is not None:
            summary["design"] = self.design
            summary["trajectories"] = self.trajectories
        if self.state_dependent is not None:
            summary["state_dependent"] = self.state_dependent
        summary["timings"] = self.timings
        summary["config"] = asdict(cfg)
        for name in ("saved", "figures", "report", "run_dir"):
            if getattr(self, name) is not None:
                summary[name] = getattr(self, name)
        return summary

    def report_lines(self) -> list[str]:
        """The text report the CLI prints: the loop, the verdict per bound, the largest safe
        coverage and scale, the design's best gains, timings and where the report is."""
        cfg = self.config
        lines = [f"taxiing closed loop, u = tan({cfg.gains[0]} p_x_hat + {cfg.gains[1]} theta_hat), "
                 f"horizon {cfg.horizon} s, x0 = {tuple(cfg.x0)}",
                 f"grid {'x'.join(map(str, self.grid['shape']))} ({self.reduction}), {cfg.accuracy}; {self.answer}",
                 f"errors: {self.error_source}"]
        labels = self.coverage.coverages if self.coverage is not None else ["given"] * len(self.bounds)
        for c, b, v, s in zip(labels, self.bounds, self.value_x0, self.safe):
            lines.append(f"  coverage {c!s:>6}: bound ({b[0]:.3f} m, {b[1]:.4f} rad)  V(x0) = {v:8.4f}  "
                         f"{'safe' if s else 'UNSAFE'}")
        if self.coverage is not None:
            lines.append(f"max safe coverage: {self.coverage.max_safe_coverage} {self.coverage.note or ''}")
        if self.max_safe_scale is not None:
            m = self.max_safe_scale
            lines.append(f"max safe scale of the bound {m['along_bound']}: {m['scale']:.4f}")
        if self.design is not None:
            d = self.design
            lines.append(f"design sweep ({len(d['a'])}x{len(d['b'])} gains at coverage {d['coverage']}): safest "
                         f"a = {d['best']['a']:.4f}, b = {d['best']['b']:.3f}, V(x0) = {d['best']['value_x0']:.3f} "
                         f"(original: {d['original']['value_x0']:.3f})")
            lines.append("  " + units_line(d["units"]))
        if self.state_dependent is not None:
            lines += state_lines(self.state_dependent)
        lines.append("timings: " + ", ".join(f"{k} {v:.1f} s" for k, v in self.timings.items()))
        if self.run_dir is not None:
            lines.append(f"results, figures and report: {self.run_dir}/report.html")
        return lines


def units_line(units: dict) -> str:
    """One line about a ``parallel.run_units`` report: units resumed and computed, where, and
    the wall, cluster-start, summed and slowest-unit times (s)."""
    t = units["timings"]
    return (f"{units['units']} units ({units['resumed']} resumed, {units['computed']} computed) on "
            f"{units['scheduler']}: {t['total_s']:.1f} s wall, {t['setup_s']:.1f} s cluster start, "
            f"{t['compute_sum_s']:.1f} s summed over units, slowest {t['slowest_unit']} ({t['slowest_unit_s']:.1f} s)")


def state_lines(sd: dict) -> list[str]:
    """Report lines of the state-dependent study: the calibration, then per bound (global box,
    per-region bound) V(x0), the safe set, the error budget, the design's best gains and the
    sampled-data loop."""
    d = sd["delta"]
    how = "split conformal" if d is None else f"PAC, delta = {d}"
    lines = [f"state-dependent bound: calibrated per region of p_x (edges {sd['partition']['edges_m']} m), "
             f"alpha = {sd['alpha']} ({how}), componentwise; beside the global box at the same guarantee",
             f"  errors: {sd['error_source']}",
             f"  global box ({sd['global_box'][0]:.3f} m, {sd['global_box'][1]:.4f} rad)"]
    for reg in sd["region_guarantee"]["regions"]:
        lo, hi = reg["state_bounds"][next(iter(reg["state_bounds"]))]
        lines.append(f"  region p_x in [{lo}, {hi}): n = {reg['n_samples']}, box ({reg['box'][0]:.3f} m, "
                     f"{reg['box'][1]:.4f} rad) [{reg['source']}]")
    for name in ("global", "state-dependent"):
        r = sd[name]
        b = r["budget"]
        line = (f"  {name:>15}: V(x0) = {r['value_x0']:8.4f} {'safe' if r['safe'] else 'UNSAFE'}, safe set "
                f"{100 * r['safe_fraction']:.1f}% of the (p_x, theta) grid, error budget {b['scale']:.3f} x")
        if "design" in r:
            best = r["design"]["best"]
            line += f", design best a = {best['a']:.4f}, b = {best['b']:.3f} (V(x0) {best['value_x0']:.3f})"
        lines.append(line)
        if "sampled" in r:
            sm = r["sampled"]
            lines.append(f"  {'':>15}  sampled at {sm['controller_period_s']} s: V(x0) = {sm['value_x0']:8.4f} "
                         f"{'safe' if sm['safe'] else 'UNSAFE'}, safe set {100 * sm['safe_fraction']:.1f}% "
                         f"({sm['answer']})")
    return lines
