"""Rover navigation in the dark (paper section 6.2): the run, composed of the stage modules.

The MPC expert's table (``tables``), its NN imitation (``policy``), both control sets and their
BRTs for T = 1..5 s (``brts``), Monte Carlo, value-guided and adversarial falsification on the
theta = 0 slice with soundness counts and worst-case rollouts from the six starts
(``baselines``), the solver-model diagnostic (``diagnostics``), NN rollouts under perfect
estimation and the lights policy (``lights``); figures, data files and the HTML report in
``report``. Expensive artefacts are cached by a hash of everything they depend on; the
lights horizons, NN bound tiles and falsifier batches are units of ``rovercore.parallel``
(resumable).
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass, field, replace

from ... import _util
from . import report
from .baselines import Counterexamples, SliceFalsification, counterexamples, falsify_slice
from .brts import NN_BOUNDS, ControllerBRTs, controller_control_set, horizon_brts
from .config import GOAL, OBSTACLES, OUTSIDE_NOTE, RoverConfig, RoverProblem, problem
from .diagnostics import SolverModel, solver_model
from .lights import LightsPolicy, lights_policy
from .policy import Imitation, NominalRuns, imitation, nominal_runs
from .refine import RoverRefinement, figure_refinement, refine_reported
from .tables import ExpertTable, expert_table

__all__ = ["RoverResult", "run"]


@dataclass(frozen=True)
class RoverResult:
    """Everything a rover run computed, by stage; ``to_json()`` is the run's summary.

    Attributes:
        config: the run's RoverConfig.
        problem: its grids, dynamics, error and times.
        expert: the MPC table; imitation: the NN.
        brts: {"mpc" | "nn": ControllerBRTs}.
        falsifiers: the slice's falsifiers against the MPC's T-max BRT.
        solver_model: the solver-model diagnostic.
        counterexamples: the worst-case rollouts from the starts.
        nominal: the NN under perfect estimation.
        lights: {"mpc" | "nn": LightsPolicy} (empty when ``config.lights`` is off).
        refinement: the reported BRT's three-valued verdict (``config.refine``), or None.
        timings: {stage + "_s": seconds}, "total_s" and, with a run directory, "report_s".
        saved: {what: path relative to the run directory} of the data files, or None.
        run_dir: the run directory, or None.
    """

    config: RoverConfig
    problem: RoverProblem
    expert: ExpertTable
    imitation: Imitation
    brts: dict
    falsifiers: SliceFalsification
    solver_model: SolverModel
    counterexamples: Counterexamples
    nominal: NominalRuns
    lights: dict
    refinement: RoverRefinement | None = None
    timings: dict = field(default_factory=dict)
    saved: dict | None = None
    run_dir: str | None = None

    def summary(self) -> dict:
        """The summary without the run directory's entries (what ``summary.json`` holds, less "saved")."""
        falsifiers = self.falsifiers.to_json()
        diagnosis = self.solver_model.to_json()
        nn = self.imitation.to_json()
        brts = {name: b.to_json() for name, b in self.brts.items()}
        lights = {name: L.to_json() for name, L in self.lights.items()}
        return {
            "grid": self.problem.grid.describe(), "table_grid": self.expert.to_json()["table_grid"],
            "accuracy": self.config.accuracy, "outside": OUTSIDE_NOTE, "max_principle": self.config.max_principle,
            "brt_volume": {name: b["brt_volume"] for name, b in brts.items()},
            "nn_mse": nn["nn_mse"], "nn_training": nn["nn_training"],
            "mc": falsifiers["mc"], "adversarial": falsifiers["adversarial"],
            "value_guided": falsifiers["value_guided"],
            "gap": diagnosis["gap"], "exact_range_brt": diagnosis["exact_range_brt"],
            "solver_path": diagnosis["solver_path"],
            "counterexamples": self.counterexamples.to_json(),
            "nn_nominal": self.nominal.to_json(),
            "rollouts": self.counterexamples.rollouts,
            "lights": lights,
            "cache": {"mpc_table": self.expert.to_json()["cache"], "nn": nn["cache"],
                      "control_set_nn": "hit" if self.brts["nn"].cache_hit else "computed"},
            "answer": {name: b["answer"] for name, b in brts.items()},
            # solves whose values fell far below l's range (verification.check_stable)
            "unstable_solves": [u for b in brts.values() for u in b["unstable_solves"]]
            + [u for L in lights.values() for u in L.get("unstable_solves", [])],
            "refinement": None if self.refinement is None else self.refinement.to_json(),
            "config": asdict(self.config),
            "timings": self.timings,
        }

    def to_json(self) -> dict:
        """The run's summary: every stage's numbers, the timings and, with a run directory, the
        saved files ("saved") and the directory ("run_dir")."""
        out = self.summary()
        if self.saved is not None:
            out["saved"] = self.saved
        if self.run_dir is not None:
            out["run_dir"] = self.run_dir
        return out

    def report_lines(self) -> list[str]:
        """What the ``rovercore rover`` command prints: the volumes, the falsifiers' counts, the
        counterexamples, the lights policy, the NN's checks, the timings and where the files are."""
        s = self.to_json()
        lines = []
        for name in ("mpc", "nn"):
            vols = ", ".join(f"T={k}: {v:.1f}" for k, v in s["brt_volume"][name].items())
            lines.append(f"{name.upper():>3} BRT volume (m^2 rad): {vols}   [{s['answer'][name]}]")
        for name in ("mc", "value_guided", "adversarial"):
            r = s[name]
            lines.append(f"{name}: {r['falsified']}/{r['states']} states falsified, {r['falsified_outside_brt']} "
                         f"outside the BRT (margin {r['margin']:.3f}), {r['brt_not_falsified']} BRT states not "
                         "falsified")
        lines.append(f"worst-case rollouts from the six start states that collide (replay-confirmed): "
                     f"{s['counterexamples']}")
        for name, L in s["lights"].items():
            lines.append(f"lights policy ({name.upper()}): {L['collisions']} collisions from the six starts, lights "
                         f"on {100 * L['lights_on_fraction']:.1f} % of the mission time ({L['mission_time_s']:.1f} s "
                         f"of missions; ended at {L['missions_ended']}; always on: {L['always_on_collisions']} "
                         "collisions)")
        nom = s["nn_nominal"]
        lines.append(f"NN validation MSE {s['nn_mse']:.4f}; under perfect estimation {nom['reached_goal']}/6 reach "
                     f"the goal, {nom['collisions']}/6 collide; cache {s['cache']}")
        if self.refinement is not None:
            lines.extend(self.refinement.refinement.report_lines())
        lines.append("timings: " + ", ".join(f"{k} {v:.1f} s" for k, v in s["timings"].items()))
        if self.run_dir is not None:
            lines.append(f"results: {self.run_dir}/report.html, {self.run_dir}/summary.json and the PNG figures "
                         "there")
        return lines


def _controller_brts(cfg: RoverConfig, prob: RoverProblem, name: str, controller, out, timings) -> ControllerBRTs:
    """One controller's control set and BRTs, timed as control_set_<name> and brts_<name>."""
    with _util.stage(timings, f"control_set_{name}", cfg.progress):
        # the network's set is cached (its bounds are the expensive part); the table's is recomputed
        cs, hit = controller_control_set(cfg, prob, name, controller, out, cached=name == "nn")
    with _util.stage(timings, f"brts_{name}", cfg.progress):
        verifications = horizon_brts(cfg, prob, controller, cs)
    return ControllerBRTs(name, cs, verifications, hit)


def _write(result: RoverResult, out: str) -> RoverResult:
    """The figures, data files, HTML report and summary.json of ``result`` in ``out``."""
    os.makedirs(out, exist_ok=True)
    cfg, prob, falsifiers = result.config, result.problem, result.falsifiers
    timings = dict(result.timings)
    t0 = time.perf_counter()
    brts = {(name, T): v for name, b in result.brts.items() for T, v in b.verifications.items()}
    reported = result.brts["mpc"].verifications[prob.horizon]
    figures = [report.figure_brts(out, prob.grid, brts, cfg.horizons),
               report.figure_rollouts(out, result.counterexamples.rollouts),
               report.figure_nn(out, prob.grid, result.imitation.network, result.brts["nn"].control_set,
                                cfg.nn_figure_time, result.nominal.runs, OBSTACLES, GOAL),
               report.figure_mc(out, prob.grid, reported, falsifiers.states, falsifiers.monte_carlo,
                                falsifiers.adversarial, cfg.mc_states, OBSTACLES, GOAL, falsifiers.exact_brt)]
    if result.solver_model.path is not None:
        figures.append(report.figure_solver_path(out, result.solver_model.path, result.solver_model.paths,
                                                 OBSTACLES, GOAL))
    if result.lights:
        figures.append(report.figure_lights(out, result.lights, OBSTACLES, GOAL, prob.grid))
    if result.refinement is not None:
        figures.append(figure_refinement(out, result.refinement))
        result.refinement.refinement.save(os.path.join(out, "refinement"))
    saved = report.write_results(
        out, brts, {"monte_carlo": falsifiers.monte_carlo, "value_guided": falsifiers.value_guided,
                    "adversarial": falsifiers.adversarial}, falsifiers.best,
        reported.at(falsifiers.states, 0.0, out_of_bounds="nan"), result.lights, prob.grid,
        {"controller": "mpc", "horizon": prob.horizon, "theta": 0.0, "error_rate": list(cfg.error_rate),
         "samples": cfg.mc_samples, "adversarial_iterations": cfg.adversarial_iterations})
    timings["report_s"] = time.perf_counter() - t0
    written = replace(result, timings=timings, saved=saved)
    summary = written.to_json()
    report.write_html(out, summary, figures)
    _util.write_json(os.path.join(out, "summary.json"), summary)
    return replace(written, run_dir=out)


def run(cfg: RoverConfig = RoverConfig(), out: str | None = None) -> RoverResult:
    """The rover case study with ``cfg``; with ``out``, its figures, data files, report.html and
    summary.json are written there (and its units kept for ``resume``)."""
    t_all = time.perf_counter()
    timings = {}
    echo = cfg.progress
    prob = problem(cfg)
    with _util.stage(timings, "mpc_table", echo):
        expert = expert_table(cfg)
    with _util.stage(timings, "nn_training", echo):
        nn = imitation(cfg, expert.controller)
    controllers = {"mpc": expert.controller, "nn": nn.network.with_bounds(**NN_BOUNDS)}
    brts = {name: _controller_brts(cfg, prob, name, ctrl, out, timings) for name, ctrl in controllers.items()}
    # the falsifiers on the theta = 0 slice: MPC controller, longest horizon
    reported = brts["mpc"].verifications[prob.horizon]
    falsifiers = falsify_slice(cfg, prob, expert.controller, reported, out, timings)
    refined = None
    if cfg.refine:
        # the slice's falsified states (the best of the falsifiers) must not land in "safe"
        with _util.stage(timings, "refinement", echo):
            refined = refine_reported(cfg, reported, falsifiers.states, falsifiers.best)
    with _util.stage(timings, "solver_model", echo):
        diagnosis = solver_model(cfg, prob, expert.controller, reported, falsifiers)
    # worst-case rollouts from the six start states (MPC: table provenance; NN: search in the box)
    with _util.stage(timings, "counterexamples", echo):
        rollouts = counterexamples(cfg, prob, controllers,
                                   {name: b.verifications[prob.horizon] for name, b in brts.items()})
    with _util.stage(timings, "nn_nominal", echo):
        nominal = nominal_runs(cfg, prob, nn.network)
    lights: dict[str, LightsPolicy] = {}
    if cfg.lights:
        with _util.stage(timings, "lights", echo):
            for name, ctrl in controllers.items():
                lights[name] = lights_policy(cfg, prob.dynamics, ctrl, prob.error, prob.grid, brts[name].control_set,
                                             out, name)
    timings["total_s"] = time.perf_counter() - t_all
    result = RoverResult(config=cfg, problem=prob, expert=expert, imitation=nn, brts=brts, falsifiers=falsifiers,
                         solver_model=diagnosis, counterexamples=rollouts, nominal=nominal, lights=lights,
                         refinement=refined, timings=timings)
    return result if out is None else _write(result, out)
