"""Soundness harness: random small problems, each checked four ways (see soundness_checks.py).

Default suite: the problems of FAST (chosen to cover the kinds in a few seconds each).
``-m slow``: seeds 0 .. SLOW_PROBLEMS - 1, every kind drawn from the seed (failure set outside a
ball), and seeds SLOW_PROBLEMS .. SLOW_PROBLEMS + SLOW_BEYOND - 1 with failure="beyond_face"
(failure beyond the grid's upper x_0 face, the rest drawn); seeds 300 .. 379 with state-dependent
bounds and / or sampled-data loops (``_state_specs``; issue 28).
A failure message starts with the problem's description, whose first words rebuild it:
``make_problem(seed=..., ...)`` from tests/soundness/soundness_problems.py.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import traceback

import jax.numpy as jnp
import numpy as np
import pytest

import rovercore as rc
from rovercore import falsify
from rovercore.interval import UnsupportedPrimitive

from soundness_checks import (control_set_violations, outside_brt_violations, replay, replay_violations,
                               value_bound_violations)
from soundness_problems import ACTIVATIONS, BOUNDS, FAILURES, LAWS, STATE_BOUNDS, Problem, make_problem, twin_bound

CHECKS = ("control_sets", "outside_brt", "replay", "value_bound")
SLOW_PROBLEMS = 200
SLOW_BEYOND = 40
# state-dependent bounds and sampled data (issue 28): seeds 300 on, the bound kind and the period
# cycling (a period of 0.03 s does not divide the horizons: the last hold is shorter)
SLOW_STATE = 60
SLOW_SAMPLED = 20  # seeds 360 on: time-only bounds, sampled at 0.05 or 0.03 s
PERIODS = (None, 0.05, 0.03)

# the fast subset: a few problems that between them cover 1-D / 2-D, one / two controls,
# every bound, both kinds of dynamics, a disturbance, a table, an MLP and a non-monotone law
BEYOND = dict(seed=105, n=1, m=1, law="monotone_tanh", bound="box", dynamics="ti", disturbance=False, horizon=0.3,
              failure="beyond_face")
FAST = [
    dict(seed=101, n=1, m=1, law="monotone_linear", bound="box", dynamics="ti", disturbance=False, horizon=0.3),
    dict(seed=102, n=1, m=2, law="sin", bound="growing_start", dynamics="tv", disturbance=True, horizon=0.345),
    dict(seed=103, n=2, m=1, law="table", bound="growing", dynamics="ti", disturbance=True, horizon=0.3),
    dict(seed=104, n=1, m=1, law="mlp", activation="tanh", bound="callable", dynamics="tv", disturbance=False,
         horizon=0.3),
    # failure just beyond the upper face, a push towards it: verify's outside="failure" rule
    BEYOND,
    # issue 28: state-dependent bounds (a JAX function of x and t, values on a grid, regions) and
    # sampled-data loops (verify(controller_period=), the falsifiers' zero-order hold)
    dict(seed=106, n=2, m=1, law="sin", dynamics="ti", disturbance=True, horizon=0.3, state_bound="fn"),
    dict(seed=107, n=1, m=1, law="monotone_linear", dynamics="tv", disturbance=False, horizon=0.345,
         state_bound="grid", period=0.05, failure="beyond_face"),
    dict(seed=108, n=2, m=2, law="table", dynamics="ti", disturbance=True, horizon=0.3, state_bound="region",
         period=0.03),
]

# batch: the falsifiers pad every chunk of states to their batch size; the default (256, 2048)
# would multiply the work of 24 states by 10 to 100
FALSIFIER_OPTIONS = {"monte_carlo": dict(samples=20), "adversarial": dict(starts=2, iterations=10, batch=32),
                     "value_guided": dict(batch=32)}


@dataclasses.dataclass
class Case:
    """One problem's verification and falsifier runs, computed once for its three checks (an
    exception is kept too, so the other checks report it without recomputing)."""

    problem: Problem
    _memo: dict = dataclasses.field(default_factory=dict)

    def _once(self, key, compute):
        if key not in self._memo:
            try:
                self._memo[key] = (True, compute())
            except Exception as exc:
                self._memo[key] = (False, exc)
        ok, value = self._memo[key]
        if not ok:
            raise value
        return value

    @property
    def verification(self):
        P = self.problem
        return self._once("verification", lambda: rc.verify(
            P.dynamics, P.controller, P.error, P.grid, P.failure, P.horizon,
            control_set_times=P.control_set_times, controller_period=P.period, progress=False))

    @property
    def runs(self) -> dict:
        P = self.problem
        args = (P.dynamics, P.controller, P.error, P.failure, P.states, P.horizon)
        zoh = {"controller_period": P.period}
        return self._once("runs", lambda: {
            "monte_carlo": falsify.monte_carlo(*args, progress=False, **zoh, **FALSIFIER_OPTIONS["monte_carlo"]),
            "adversarial": falsify.adversarial(*args, progress=False, **zoh, **FALSIFIER_OPTIONS["adversarial"]),
            # value_guided reads the period from the verification (problem["controller_period"])
            "value_guided": falsify.value_guided(P.dynamics, P.controller, P.error, P.failure, P.states,
                                                 self.verification, keep_errors=True, progress=False,
                                                 **FALSIFIER_OPTIONS["value_guided"]),
        })


@functools.lru_cache(maxsize=2)  # the three checks of one problem run one after the other
def case(spec: tuple) -> Case:
    return Case(make_problem(**dict(spec)))


def _record(P: Problem, check: str, outcome: str, messages) -> None:
    """With $ROVERCORE_SOUNDNESS_LOG set, one JSON line per check (the problem's description,
    the outcome and every message), written as it happens: a long run keeps what it found."""
    path = os.environ.get("ROVERCORE_SOUNDNESS_LOG")
    if path:
        with open(path, "a") as fh:
            fh.write(json.dumps({"seed": P.seed, "kinds": P.kinds, "check": check, "outcome": outcome,
                                 "problem": P.describe(), "messages": list(messages)}) + "\n")


def run_check(spec: dict, check: str) -> None:
    c = case(tuple(sorted(spec.items())))
    P = c.problem
    try:
        info = _run_check(c, P, check)
    except pytest.skip.Exception as exc:
        _record(P, check, "skipped", [str(exc)])
        raise
    except BaseException as exc:
        _record(P, check, "failed", [str(exc)])
        raise
    _record(P, check, "passed", [info])


def _run_check(c: Case, P: Problem, check: str) -> str:
    """Runs one check (fails the test on a violation); returns what it looked at."""
    try:
        if check == "control_sets":
            fixed = P.kinds["bound"] == "box" or P.kinds["state_bound"] in ("grid", "region")
            times = None if fixed else np.linspace(0.0, P.horizon, 6)
            cs = rc.control_set(P.controller, P.error, P.grid, times, dynamics=P.dynamics, progress=False)
            found = control_set_violations(P, cs, "control_set()", P.seed)
            if c.verification.control_set is not None:
                # a sampled-data verification's set holds the errors grown by the drift over a period
                found += control_set_violations(P, c.verification.control_set, "verify's control set", P.seed + 1,
                                                inflate=P.period is not None)
        elif check == "outside_brt":
            found = outside_brt_violations(P, c.verification, c.runs)
        elif check == "replay":
            found, replayed = replay_violations(P, c.runs, seed=P.seed)
        else:
            found, compared = value_bound_violations(P, c.verification, c.runs)
    except UnsupportedPrimitive as exc:
        # issue 26 item 3 allows a clear refusal naming the primitive; it must be one, not a crash
        if "primitive" not in str(exc):
            raise
        pytest.skip(f"refused (issue 26 item 3 allows it): {exc} [{P.describe()[:160]}]")
    except Exception as exc:  # the library refused or crashed on a problem the API accepts
        pytest.fail(f"{P.describe()}\n{check}: {type(exc).__name__}: {exc}\n{traceback.format_exc(limit=6)}",
                    pytrace=False)
    assert not found, f"{P.describe()}\n{check}: {len(found)} violation(s):\n  " + "\n  ".join(found)
    if check == "control_sets":
        return f"{P.grid.size if hasattr(P.grid, 'size') else int(np.prod(P.grid.shape))} nodes"
    falsified = {k: int(np.sum(r.falsified)) for k, r in c.runs.items()}
    return (f"falsified {falsified}" + (f"; {replayed} witnesses integrated" if check == "replay" else "")
            + (f"; {compared} (falsifier, start) pairs compared" if check == "value_bound" else ""))


def _id(spec: dict) -> str:
    keys = ("seed", "n", "m", "law", "bound", "dynamics", "failure", "state_bound", "period")
    return "-".join(str(spec[k]) for k in keys if k in spec)


def _params(specs):
    return [pytest.param(s, check, id=f"{_id(s)}-{check}") for s in specs for check in CHECKS]


@pytest.mark.parametrize("spec, check", _params(FAST))
def test_fast_subset(spec, check):
    run_check(spec, check)


@pytest.mark.slow
@pytest.mark.parametrize("spec, check", _params([{"seed": s} for s in range(SLOW_PROBLEMS)]
                                                + [{"seed": s, "failure": "beyond_face"}
                                                   for s in range(SLOW_PROBLEMS, SLOW_PROBLEMS + SLOW_BEYOND)]))
def test_random_problem(spec, check):
    run_check(spec, check)


def _state_specs():
    """Seeds 300 on: the state bound cycles fn / grid / region, the period None / 0.05 / 0.03
    s every three seeds, and every fourth problem has the beyond_face failure set."""
    out = []
    for i in range(SLOW_STATE):
        s = 300 + i
        spec = {"seed": s, "state_bound": STATE_BOUNDS[i % 3]}
        if PERIODS[(i // 3) % 3] is not None:
            spec["period"] = PERIODS[(i // 3) % 3]
        if i % 4 == 3:
            spec["failure"] = "beyond_face"
        out.append(spec)
    for i in range(SLOW_SAMPLED):
        spec = {"seed": 300 + SLOW_STATE + i, "period": PERIODS[1 + i % 2]}
        if i % 4 == 3:
            spec["failure"] = "beyond_face"
        out.append(spec)
    return out


@pytest.mark.slow
@pytest.mark.parametrize("spec, check", _params(_state_specs()))
def test_random_state_or_sampled_problem(spec, check):
    run_check(spec, check)


# ----------------------------------------------------------------------------- the harness itself
def test_fast_subset_covers_the_kinds():
    kinds = [make_problem(**s).kinds for s in FAST]
    assert {k["n"] for k in kinds} == {1, 2} and {k["m"] for k in kinds} == {1, 2}
    assert set(BOUNDS) <= {k["bound"] for k in kinds}
    assert {k["dynamics"] for k in kinds} == {"ti", "tv"} and {k["disturbance"] for k in kinds} == {True, False}
    assert {k["failure"] for k in kinds} == set(FAILURES)
    laws = {k["law"] for k in kinds}
    assert {"table", "mlp"} <= laws and laws & {"sin", "pwl", "lookup", "square"} and laws & {"monotone_linear",
                                                                                                "monotone_tanh"}
    assert set(STATE_BOUNDS) <= {k["state_bound"] for k in kinds}
    sampled = [k for k in kinds if k["period"] is not None]
    assert sampled and {k["failure"] for k in sampled} == set(FAILURES)


def test_slow_seeds_cover_every_kind():
    kinds = [make_problem(s).kinds for s in range(SLOW_PROBLEMS)]
    assert set(LAWS) == {k["law"] for k in kinds}
    assert set(ACTIVATIONS) == {k["activation"] for k in kinds if k["law"] == "mlp"}
    assert set(BOUNDS) == {k["bound"] for k in kinds}
    for key, values in (("n", {1, 2}), ("m", {1, 2}), ("dynamics", {"ti", "tv"}), ("disturbance", {True, False})):
        assert {k[key] for k in kinds} == values


def test_problem_is_rebuilt_from_its_description():
    P = make_problem(7, law="lookup")
    Q = make_problem(7, law="lookup")
    assert P.describe() == Q.describe() and P.describe().startswith("problem make_problem(seed=7, law='lookup')")
    assert np.array_equal(P.states, Q.states)


@pytest.mark.parametrize("seed", [11, 12, 13, 14, 15, 16, 17, 18])
def test_twins_match_the_library(seed):
    """The replay integrates the twin: it must be the same problem as the library's."""
    for law in LAWS:
        P = make_problem(seed, law=law, bound=BOUNDS[seed % 4], dynamics="tv" if seed % 2 else "ti",
                         disturbance=True, failure=FAILURES[(seed // 2) % 2])
        rng = np.random.default_rng(seed)
        for _ in range(5):
            x = rng.uniform(-1.9, 1.9, P.n)
            t = float(rng.uniform(0.0, P.horizon))
            u = rng.uniform(P.u_lo, P.u_hi)
            d = rng.uniform(np.asarray(P.dynamics.d_lo), np.asarray(P.dynamics.d_hi))
            lib = np.asarray(P.dynamics(jnp.asarray(x, jnp.float32), jnp.asarray(u, jnp.float32), t,
                                        jnp.asarray(d, jnp.float32)), float)
            np.testing.assert_allclose(P.twin.f(x, t, u, d), lib, rtol=1e-5, atol=1e-5, err_msg=P.describe())
            np.testing.assert_allclose(P.twin.pi(x), np.asarray(P.controller.one(jnp.asarray(x, jnp.float32)), float),
                                       rtol=1e-5, atol=1e-5, err_msg=P.describe())
            np.testing.assert_allclose(twin_bound(P, t)[0], rc.perception.error_bound(P.error, t, P.n), rtol=1e-6,
                                       atol=1e-7, err_msg=P.describe())
            assert P.twin.l(x) == pytest.approx(float(P.failure(jnp.asarray(x, jnp.float32))), abs=1e-5)
    for sb in STATE_BOUNDS if seed % 2 == 0 else ():  # state-dependent bounds, in their domains and beyond
        P = make_problem(seed, state_bound=sb)
        rng = np.random.default_rng(seed)
        X = rng.uniform(-4.5, 4.5, (16, P.n))
        for t in rng.uniform(0.0, P.horizon, 3):
            lib = np.stack([np.asarray(P.error.at(jnp.asarray(x, jnp.float32), float(t)), float) for x in X])
            np.testing.assert_allclose(twin_bound(P, float(t), X), lib, rtol=1e-5, atol=1e-6, err_msg=P.describe())


def test_control_set_check_catches_a_shrunk_set():
    P = make_problem(5, n=1, law="monotone_linear", bound="box")
    cs = rc.control_set(P.controller, P.error, P.grid, None, dynamics=P.dynamics, progress=False)
    assert control_set_violations(P, cs, "computed", 0) == []
    mid = 0.5 * (cs.lo + cs.hi)
    shrunk = dataclasses.replace(cs, lo=mid - 0.45 * (cs.hi - cs.lo), hi=mid + 0.45 * (cs.hi - cs.lo))
    assert control_set_violations(P, shrunk, "shrunk", 0)


def test_replay_check_catches_a_false_witness_and_an_inadmissible_piece():
    """A safe start with zero error 'reported' falsified, and a piece larger than ebar, are caught."""
    P = make_problem(3, n=1, m=1, law="monotone_linear", bound="growing", dynamics="ti", disturbance=False,
                     horizon=0.3)
    K = 30
    x0 = np.array([0.0])  # l(0) = r / 2 > 0; with no error the law holds it near 0
    m_all, m_end, edges = replay(P, x0, np.zeros((K, 1)), None, 0.01)
    assert m_all > 0 and edges[-1] == pytest.approx(0.3)

    class Fake:
        states = x0[None].astype(np.float32)
        min_l = np.array([-1.0])
        falsified = np.array([True])
        dt = 0.01
        errors = np.zeros((1, K, 1))

    found, replayed = replay_violations(P, {"fake": Fake()})
    assert replayed == 1 and len(found) == 1 and "replay min l" in found[0]
    Fake.errors = np.full((1, K, 1), 1e-3)  # at t = 0 the growing bound is 0: inadmissible
    found, _ = replay_violations(P, {"fake": Fake()})
    assert "error piece 0" in found[0]


def test_outside_brt_check_catches_a_brt_computed_for_a_smaller_bound():
    """Verify with perfect perception, falsify under a box that lets the error pick any control: falsified states lie outside."""
    P = make_problem(9, n=1, m=1, law="monotone_linear", bound="box", dynamics="ti", disturbance=False,
                     horizon=0.5)
    ver = rc.verify(P.dynamics, P.controller, rc.BoxError([0.0]), P.grid, P.failure, P.horizon, progress=False)
    adv = falsify.adversarial(P.dynamics, P.controller, rc.BoxError([1.5]), P.failure, P.states, P.horizon,
                              progress=False, **FALSIFIER_OPTIONS["adversarial"])
    assert outside_brt_violations(P, ver, {"adversarial": adv})


def test_value_bound_check_catches_a_brt_computed_for_a_smaller_bound():
    """(d)'s negative control: V of perfect perception is no lower bound of the trajectories a
    larger error box allows; the check must see trajectories below it."""
    P = make_problem(9, n=1, m=1, law="monotone_linear", bound="box", dynamics="ti", disturbance=False,
                     horizon=0.5)
    ver = rc.verify(P.dynamics, P.controller, rc.BoxError([0.0]), P.grid, P.failure, P.horizon, progress=False)
    adv = falsify.adversarial(P.dynamics, P.controller, rc.BoxError([1.5]), P.failure, P.states, P.horizon,
                              progress=False, **FALSIFIER_OPTIONS["adversarial"])
    found, compared = value_bound_violations(P, ver, {"adversarial": adv})
    assert compared == len(P.states) and found and "go below V" in found[0]
    # the quantitative bound itself, not only the sign: trajectories that stay in the grid
    assert "(stays in the grid): min l in the grid" in found[0]


def test_beyond_face_family_is_caught_with_outside_exit():
    """The beyond_face family exercises the outside rule: on the fast subset's problem, the
    default verify() passes (b) and (d) (the fast subset checks it), while outside="exit" (the
    extrapolated boundary: trajectories that leave count as safe) breaks (d) against the twin's
    unbounded replays, and (b) against the falsifiers' confirmed witnesses."""
    c = case(tuple(sorted(BEYOND.items())))
    P = c.problem
    assert P.kinds["failure"] == "beyond_face" and all(P.twin.l(x) > 0 for x in np.asarray(P.states, float))
    exit_ = rc.verify(P.dynamics, P.controller, P.error, P.grid, P.failure, P.horizon, outside="exit",
                      control_set_times=P.control_set_times, progress=False)
    assert not exit_.brt().any()  # l > 0 on the whole grid: the extrapolated boundary sees no failure
    found, compared = value_bound_violations(P, exit_, c.runs)
    assert compared and found, "outside='exit' should put V above the unbounded trajectories' min l"
    assert "(leaves the grid): the unbounded replay fails" in found[0]
    assert outside_brt_violations(P, exit_, c.runs)
    assert value_bound_violations(P, c.verification, c.runs)[0] == []
