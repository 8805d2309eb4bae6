"""Sampling and search baselines against the MPC's BRT: Monte Carlo, the value-guided worst case and
the adversarial search on the theta = 0 slice, and worst-case rollouts (counterexamples) from the starts."""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from ... import _util, falsify
from ...controllers import TabulatedController
from ...falsify import Falsification
from ...falsify.backends import choose_kernel
from ...rollout import confirm, rollout
from ...verification import Verification
from .. import cache
from .brts import exact_range_brt
from .config import STARTS, RoverConfig, RoverProblem, failure, parallel_options

__all__ = ["slice_states", "SliceFalsification", "falsify_slice", "Counterexamples", "counterexamples",
           "REPORT_KEYS"]

REPORT_KEYS = ("states", "falsified", "falsified_outside_brt", "falsified_outside_brt_without_margin",
               "brt_not_falsified", "margin", "candidates_not_confirmed", "replay_margin")
"""The soundness report's entries each falsifier's summary carries."""


def slice_states(cfg: RoverConfig) -> np.ndarray:
    """(B, 3) states of the theta = 0 slice: ``cfg.mc_states`` per axis of (p_x, p_y), those
    outside the obstacles."""
    xs = np.linspace(cfg.lo[0], cfg.hi[0], cfg.mc_states)
    ys = np.linspace(cfg.lo[1], cfg.hi[1], cfg.mc_states)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    states = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], -1)
    return states[np.asarray(jax.vmap(failure)(jnp.asarray(states, jnp.float32))) > 0]


@dataclass(frozen=True)
class SliceFalsification:
    """The falsifiers on the slice's states against the reported T-max MPC BRT.

    Attributes:
        states: (B, 3) the slice's states.
        monte_carlo, value_guided, adversarial: Falsification on them (value_guided: the best
            of its guides per state).
        guides: {"reported_brt": ..., "exact_range_brt": ...}: the value-guided run per guide.
        best: their best per state (``falsify.best_of``), with its error signals.
        reports: {"mc" | "value_guided" | "adversarial": ``falsify.soundness_report``}.
        exact_brt: the exact-range BRT (a diagnostic and a guide), or None.
        samples, iterations, starts: Monte Carlo samples per state; adversarial iterations and starts.
    """

    states: np.ndarray
    monte_carlo: Falsification
    value_guided: Falsification
    adversarial: Falsification
    guides: dict
    best: Falsification
    reports: dict
    exact_brt: Verification | None
    samples: int
    iterations: int
    starts: int

    def _counts(self, name: str) -> dict:
        return {k: self.reports[name][k] for k in REPORT_KEYS}

    def to_json(self) -> dict:
        """{"mc", "adversarial", "value_guided"}: each falsifier's soundness counts and settings."""
        mc = self.monte_carlo
        return {
            "mc": {**self._counts("mc"), "samples": self.samples, "method": mc.method,
                   "snapshots_falsified": {str(k): int(mc.falsified_at(k).sum()) for k in mc.snapshots}},
            "adversarial": {**self._counts("adversarial"), "iterations": self.iterations,
                            "starts": "projected gradient from the value-guided signal"
                                      + (f", from zero and from {self.starts - 1} random signals"
                                         if self.starts > 1 else " and from zero")},
            "value_guided": {**self._counts("value_guided"),
                             "guides": {g: int(r.falsified.sum()) for g, r in self.guides.items()}},
        }


def falsify_slice(cfg: RoverConfig, prob: RoverProblem, table: TabulatedController, brt: Verification,
                  out: str | None, timings: dict) -> SliceFalsification:
    """Monte Carlo, the value-guided worst case (guided by ``brt`` and, with
    ``cfg.exact_range_guide``, by the exact-range BRT too) and the adversarial search from its
    signals, on ``slice_states(cfg)`` over the longest horizon; the stages' times go to
    ``timings`` (monte_carlo, value_guided, exact_range_brt, value_guided_exact_guide, adversarial)."""
    states = slice_states(cfg)
    par = parallel_options(cfg, out)
    echo = cfg.progress
    dyn, err, T = prob.dynamics, prob.error, prob.horizon
    with _util.stage(timings, "monte_carlo", echo):
        kernel = choose_kernel("auto", dyn, table, failure, cfg.dt)
        # the backend in the key: the unit files of two backends never mix; "loop-rk4": the
        # continuous loop with replay-confirmed witnesses
        mc_key = cache.key("rover-mc", "loop-rk4", table.fingerprint(), cfg.error_rate, T, cfg.mc_samples, cfg.dt,
                           cfg.seed, states, "jax" if kernel is None else kernel.name)
        mc = falsify.in_batches("monte_carlo", dyn, table, err, failure, states, T, samples=cfg.mc_samples,
                                dt=cfg.dt, seed=cfg.seed, key=mc_key, progress=cfg.progress, **par)
        report_mc = falsify.soundness_report(brt, mc)
    # the value function's own worst-case policy, then the adversarial search from its signals
    # (and from zero and random signals): the strongest falsifier here, for the soundness count
    with _util.stage(timings, "value_guided", echo):
        guided = falsify.value_guided(dyn, table, err, failure, states, brt, dt=cfg.dt, keep_errors=True,
                                      progress=cfg.progress)
    guides = {"reported_brt": guided}
    exact_brt = None
    if cfg.exact_range_guide:
        with _util.stage(timings, "exact_range_brt", echo):
            exact_brt = exact_range_brt(cfg, prob, table)
        with _util.stage(timings, "value_guided_exact_guide", echo):
            guides["exact_range_brt"] = falsify.value_guided(dyn, table, err, failure, states, exact_brt, dt=cfg.dt,
                                                             keep_errors=True, progress=cfg.progress)
            guided = falsify.best_of(*guides.values())
    report_guided = falsify.soundness_report(brt, guided)
    with _util.stage(timings, "adversarial", echo):
        adversarial_key = cache.key("rover-adversarial", mc_key, cfg.adversarial_iterations, cfg.adversarial_starts,
                                    guided.errors)
        adversarial = falsify.in_batches("adversarial", dyn, table, err, failure, states, T, dt=cfg.dt,
                                         seed=cfg.seed, iterations=cfg.adversarial_iterations,
                                         starts=cfg.adversarial_starts, init_errors=guided.errors,
                                         key=adversarial_key, progress=cfg.progress, **par)
        report_adversarial = falsify.soundness_report(brt, adversarial)
    return SliceFalsification(
        states=states, monte_carlo=mc, value_guided=guided, adversarial=adversarial, guides=guides,
        best=falsify.best_of(mc, guided, adversarial),
        reports={"mc": report_mc, "value_guided": report_guided, "adversarial": report_adversarial},
        exact_brt=exact_brt, samples=cfg.mc_samples, iterations=cfg.adversarial_iterations,
        starts=cfg.adversarial_starts)


@dataclass(frozen=True)
class Counterexamples:
    """Worst-case rollouts from the six starts per controller.

    ``rollouts``: {name: [{"x0", "collided", "min_l", "policy", "confirmed", "replay_min_l",
    "value_x0", "x" (K + 1, 3), "x_hat" (K, 3)}]}; ``confirmed``: the collision replays
    (``falsify.replay``)."""

    rollouts: dict

    def to_json(self) -> dict:
        """{name: the number of replay-confirmed collisions}."""
        return {name: int(sum(r["confirmed"] for r in runs)) for name, runs in self.rollouts.items()}


def counterexamples(cfg: RoverConfig, prob: RoverProblem, controllers: dict,
                    brts: dict[str, Verification]) -> Counterexamples:
    """Worst-case rollouts over the longest horizon from ``STARTS`` for each of ``controllers``
    ({name: controller}) steered by its BRT ``brts[name]`` (MPC: the table's provenance; NN:
    the search in the box); a counterexample is a collision the independent replay confirms."""
    out = {}
    for name, ctrl in controllers.items():
        out[name] = []
        for x0 in STARTS:
            r = rollout(prob.dynamics, ctrl, prob.error, failure, np.asarray(x0), prob.horizon, policy="worst",
                        verification=brts[name], dt=cfg.dt, fast=not cfg.exact_counterexamples)
            r = confirm(r, prob.dynamics, ctrl, prob.error, failure, dt=cfg.dt)
            out[name].append({"x0": list(x0), "collided": r.collided, "min_l": r.min_l, "policy": r.policy,
                              "confirmed": bool(r.collided and r.confirmed), "replay_min_l": r.replay_min_l,
                              "value_x0": float(brts[name].at(np.asarray(x0))),
                              "x": r.x.tolist(), "x_hat": r.x_hat.tolist()})
    return Counterexamples(out)
