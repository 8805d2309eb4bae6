"""Small random closed-loop problems for the soundness harness, each with a NumPy twin.

``make_problem(seed, **kinds)`` draws one problem from ``np.random.default_rng(seed)``:
the kinds (state dimension, controls, law, error bound, dynamics, disturbance, horizon)
first, then every number. Any kind can be forced by keyword (the fast subset does); what
was forced and what was drawn is in ``Problem.describe()``, which every failure message
carries, so ``make_problem(**problem.kinds, seed=problem.seed)`` rebuilds it exactly.

Every problem lives on the grid [-2, 2]^n. Its failure set is one of two kinds:
- ``failure="outer_ball"`` (the default, never drawn: the seeds' draws predate the kind):
  outside a ball of radius r <= 1.6, l(x) = (r^2 - |x|^2) / (2 r) (about the distance to the
  sphere near it, in state units); the grid's faces lie inside the failure set.
- ``failure="beyond_face"``: the half-space x_0 >= c with c in [2.05, 2.3], just beyond the
  upper x_0 face, l(x) = c - x_0 (> 0 on the whole grid), and a constant push b_0 in
  [1.5, 2.5] towards that face. Trajectories leave the grid through it and reach failure
  only on the unbounded space, where the twin integrates: the family exercises verify()'s
  outside="failure" rule (outside="exit" calls them safe).
The drift is linear and unstable (A has eigenvalues with positive real part), so the
bounded control has to work against it and the error and disturbance can defeat it: the
BRT is neither empty nor everything.

Two kinds are never drawn (every seed's draws stay as they were), only forced:
- ``state_bound`` ("fn", "grid" or "region"; default None): the error bound is state-dependent
  (``rovercore.state_error``) instead of the drawn time-only one: "fn" a JAX function
  ebar(x, t) = b0 + b1 x_0^2 (1 + a sin(w t)) on [-4, 4]^n (0 outside), "grid" values on a
  7^n grid over [-2.5, 2.5]^n (multilinear between nodes, 0 outside), "region" piecewise
  constant in x_0 on three bins (edges -0.7, 0.4). Their numbers come from a third stream
  (``default_rng([seed, 3])``); ``kinds["bound"]`` then reads "state".
- ``period`` (a float in s; default None): the controller is sampled every ``period`` s and
  its control held (zero-order hold): verify(controller_period=), the falsifiers' loop and the
  twin's replay are the sampled-data loop.

The twin (``Problem.twin``) is the same problem written again in float64 NumPy (and
SciPy for a table): the dynamics f(x, t, u, d), the law pi(x_hat), the bound ebar(x, t) and
l(x). The witness replay integrates the twin, so it shares no code with the library's
rollouts. ``test_twins_match_the_library`` checks twin against library on random inputs.

The JAX functions are module-level and take their numbers as traced params, so problems
of the same family reuse the library's compiled programs where the library allows it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from scipy.interpolate import RegularGridInterpolator

import rovercore as rc
from rovercore.controllers.mlp import ACTIVATIONS
from rovercore.state_error import GridError, RegionError, StateDependentError

DT = 0.01  # the falsifiers' default piece length (s)
LAWS = ("monotone_linear", "monotone_tanh", "sin", "pwl", "lookup", "square", "table", "mlp")
BOUNDS = ("box", "growing", "growing_start", "callable")
HORIZONS = (0.3, 0.4, 0.5, 0.345)  # 0.345 s: not a multiple of dt, the last piece is 5 ms
GRID_NODES = {1: (41,), 2: (31, 31)}
LOOKUP_LO, LOOKUP_H, LOOKUP_N = -3.0, 1.0, 7  # the lookup law's entries at -3, -2, ..., 3
LO, HI = -2.0, 2.0
FAILURES = ("outer_ball", "beyond_face")
STATE_BOUNDS = ("fn", "grid", "region")
STATE_DOMAIN = 4.0  # "fn": the bound's domain [-4, 4]^n
BOUND_GRID = (-2.5, 2.5, 7)  # "grid": the bound's own grid, per axis
REGION_EDGES = (-0.7, 0.4)  # "region": the bins of x_0


# ----------------------------------------------------------------------------- dynamics
def f0_ti(x, t, p):
    return p["A"] @ x + p["b"]


def f0_tv(x, t, p):
    # a drift that acts mostly early in the horizon (b e^{-c t}) and a gain that oscillates:
    # reading t as solver time (t - T) or as 0 gives a different system
    return (p["A"] @ x) * (1.0 + p["a1"] * jnp.cos(p["w"] * t)) + p["b"] * jnp.exp(-p["c"] * t)


def G_ti(x, t, p):
    return p["B"]


def G_tv(x, t, p):
    return p["B"] * (1.0 + p["g1"] * jnp.sin(p["w"] * t))


def Gd_fn(x, t, p):
    return p["D"]


def _twin_dynamics(p, tv: bool):
    A, b, B = (np.asarray(p[k], float) for k in ("A", "b", "B"))
    D = np.asarray(p["D"], float) if "D" in p else None
    if tv:
        a1, w, c, g1 = (float(p[k]) for k in ("a1", "w", "c", "g1"))

    def f(x, t, u, d):
        if tv:
            out = (A @ x) * (1.0 + a1 * np.cos(w * t)) + b * np.exp(-c * t) + (B * (1.0 + g1 * np.sin(w * t))) @ u
        else:
            out = A @ x + b + B @ u
        if D is not None and d is not None:
            out = out + D @ d
        return out

    return f


# ----------------------------------------------------------------------------- laws
def law_linear(xh, p):
    return -p["K"] @ xh + p["k0"]


def law_tanh(xh, p):
    return p["s"] * jnp.tanh(-p["K"] @ xh)


def law_sin(xh, p):
    return -p["K"] @ xh + p["c"] * jnp.sin(p["w"] * xh[0])


def law_pwl(xh, p):
    # continuous, piecewise linear, through a comparison that feeds a select
    z = xh[0] - p["th"]
    return -p["K"] @ xh + p["c"] * jnp.where(z > 0, z, -p["r"] * z)


def law_lookup(xh, p):
    # a lookup-table law: a float -> int index (floor, convert) feeding an input-dependent
    # gather, linearly interpolated between the entries (continuous in x_hat)
    z = (xh[0] - LOOKUP_LO) / LOOKUP_H
    i = jnp.clip(jnp.floor(z), 0, LOOKUP_N - 2).astype(jnp.int32)
    w = z - i.astype(z.dtype)
    return -p["K"] @ xh + p["c"] * (p["vals"][i] * (1.0 - w) + p["vals"][i + 1] * w)


def law_square(xh, p):
    return -p["K"] @ xh + p["c"] * xh[0] * xh[0]


_LAW_FN = {"monotone_linear": law_linear, "monotone_tanh": law_tanh, "sin": law_sin, "pwl": law_pwl,
           "lookup": law_lookup, "square": law_square}


def _twin_law(kind, p):
    q = {k: np.asarray(v, float) for k, v in p.items()}
    K = q["K"]
    if kind == "monotone_linear":
        return lambda xh: -K @ xh + q["k0"]
    if kind == "monotone_tanh":
        return lambda xh: q["s"] * np.tanh(-K @ xh)
    if kind == "sin":
        return lambda xh: -K @ xh + q["c"] * np.sin(q["w"] * xh[0])
    if kind == "pwl":
        return lambda xh: -K @ xh + q["c"] * ((xh[0] - q["th"]) if xh[0] - q["th"] > 0
                                              else -q["r"] * (xh[0] - q["th"]))
    if kind == "lookup":
        def lookup(xh):
            z = (xh[0] - LOOKUP_LO) / LOOKUP_H
            i = int(min(max(np.floor(z), 0), LOOKUP_N - 2))
            return -K @ xh + q["c"] * (q["vals"][i] * (1.0 - (z - i)) + q["vals"][i + 1] * (z - i))

        return lookup
    if kind == "square":
        return lambda xh: -K @ xh + q["c"] * xh[0] * xh[0]
    raise ValueError(kind)


def _twin_mlp(weights, act, slope=0.01):
    ws = [(np.asarray(W, float), np.asarray(b, float)) for W, b in weights]
    acts = {"relu": lambda z: np.maximum(z, 0.0), "leaky_relu": lambda z: np.where(z >= 0, z, slope * z),
            "tanh": np.tanh, "sigmoid": lambda z: 1.0 / (1.0 + np.exp(-z)), "identity": lambda z: z}
    names = (act, "identity")

    def pi(xh):
        z = np.asarray(xh, float)
        for (W, b), a in zip(ws, names):
            z = acts[a](W @ z + b)
        return z

    return pi


# ----------------------------------------------------------------------------- bounds
def _bump(b0, b1, T):
    b0j, b1j = jnp.asarray(b0, jnp.float32), jnp.asarray(b1, jnp.float32)

    def bound(t):  # largest at T / 2, smallest at both ends
        return b0j + b1j * (4.0 * t * (T - t) / (T * T))

    bound.__name__ = f"bump(b0={np.round(b0, 4).tolist()}, b1={np.round(b1, 4).tolist()}, T={T})"
    return bound


# ----------------------------------------------------------------------------- problem
@dataclass(frozen=True)
class Twin:
    """Float64 NumPy versions: f(x (n,), t, u (m,), d (k,) or None) -> (n,), pi(x_hat (n,)) ->
    (m,) before the actuator clip, ebar(t) -> (n,) (time-only bounds; None for a state bound),
    l(x) -> float, and ebar_x(X (N, n), t) -> (N, n), the bound at states (every kind)."""

    f: Callable
    pi: Callable
    ebar: Callable | None
    l: Callable
    ebar_x: Callable


@dataclass(frozen=True)
class Problem:
    seed: int
    kinds: dict
    forced: tuple
    numbers: dict
    grid: rc.Grid
    dynamics: rc.ControlAffineDynamics
    controller: Any
    error: Any
    failure: Callable
    horizon: float
    states: np.ndarray  # (24, n) falsifier starts (see make_problem: where depends on the failure kind)
    control_set_times: np.ndarray | None  # verify's control-set times (time-varying bounds)
    twin: Twin = field(repr=False)

    @property
    def n(self) -> int:
        return self.grid.ndim

    @property
    def period(self) -> float | None:
        """The zero-order hold's period (s), None for the continuous loop."""
        return self.kinds["period"]

    @property
    def state_dependent(self) -> bool:
        return self.kinds["state_bound"] is not None

    @property
    def u_lo(self) -> np.ndarray:
        return np.asarray(self.dynamics.u_lo, float)

    @property
    def u_hi(self) -> np.ndarray:
        return np.asarray(self.dynamics.u_hi, float)

    def describe(self) -> str:
        """One line that rebuilds the problem, then its numbers."""
        forced = {k: self.kinds[k] for k in self.forced}
        call = f"make_problem(seed={self.seed}" + "".join(f", {k}={v!r}" for k, v in forced.items()) + ")"
        return (f"problem {call}: kinds {json.dumps(self.kinds)}; numbers "
                f"{json.dumps(self.numbers, default=lambda a: np.round(np.asarray(a, float), 5).tolist())}")


def draw_kinds(rng) -> dict:
    n = int(rng.choice([1, 2]))
    law = str(rng.choice(LAWS))
    return {"n": n, "m": int(rng.choice([1, 2])), "law": law,
            "activation": str(rng.choice(ACTIVATIONS)) if law == "mlp" else None,
            "bound": str(rng.choice(BOUNDS)), "dynamics": str(rng.choice(["ti", "tv"])),
            "disturbance": bool(rng.random() < 0.5), "horizon": float(rng.choice(HORIZONS))}


def make_problem(seed: int, **forced) -> Problem:
    rng = np.random.default_rng(seed)
    kinds = draw_kinds(rng)
    kinds["failure"] = "outer_ball"  # not drawn: the draws of every seed stay as they were
    kinds["state_bound"] = None  # not drawn either
    kinds["period"] = None
    unknown = set(forced) - set(kinds)
    if unknown:
        raise ValueError(f"unknown kinds {sorted(unknown)}; the kinds are {sorted(kinds)}")
    kinds.update(forced)
    if kinds["law"] == "mlp" and kinds["activation"] is None:
        kinds["activation"] = str(rng.choice(ACTIVATIONS))
    if kinds["law"] != "mlp":
        kinds["activation"] = None
    if kinds["failure"] not in FAILURES:
        raise ValueError(f"failure={kinds['failure']!r}; the kinds of failure set are {FAILURES}")
    if kinds["state_bound"] not in (None,) + STATE_BOUNDS:
        raise ValueError(f"state_bound={kinds['state_bound']!r}; the kinds are {STATE_BOUNDS} (or None)")
    if kinds["period"] is not None and not (float(kinds["period"]) > 0):
        raise ValueError(f"period={kinds['period']!r} must be None or a positive time in s")
    n, m, T = kinds["n"], kinds["m"], kinds["horizon"]
    beyond = kinds["failure"] == "beyond_face"
    # the family's own numbers come from a second stream, so the main draws stay the seed's
    rng_f = np.random.default_rng([seed, 2])
    push, c_face = float(rng_f.uniform(1.5, 2.5)), float(rng_f.uniform(2.05, 2.3))
    f32 = lambda a: jnp.asarray(np.asarray(a, float), jnp.float32)

    # dynamics: x' = A x (+ b) + B u (+ D d), A unstable
    if n == 1:
        A = np.array([[rng.uniform(0.3, 1.2)]])
    else:
        a1, a2, w = rng.uniform(0.2, 1.0), rng.uniform(0.2, 1.0), rng.uniform(-1.0, 1.0)
        A = np.array([[a1, w], [-w, a2]])
    B = rng.uniform(0.6, 1.2, (n, m)) * rng.choice([-1.0, 1.0], (n, m))
    if n == 2 and m == 1:
        B = np.abs(B)
    p = {"A": A, "b": rng.uniform(-0.2, 0.2, n), "B": B}
    tv = kinds["dynamics"] == "tv"
    if tv:
        p.update(a1=rng.uniform(0.2, 0.6), w=rng.uniform(4.0, 12.0), c=rng.uniform(3.0, 10.0),
                 g1=rng.uniform(0.2, 0.5))
        p["b"] = rng.uniform(0.5, 1.5, n) * rng.choice([-1.0, 1.0], n)  # strong, but only early
    if beyond:
        p["b"] = np.asarray(p["b"], float).copy()
        p["b"][0] = push  # towards the upper x_0 face (in tv: b e^{-c t}, early in the horizon)
    umax = rng.uniform(0.8, 1.5, m)
    dyn_kw = {}
    if kinds["disturbance"]:
        p["D"] = rng.uniform(0.2, 0.6, (n, 1)) * rng.choice([-1.0, 1.0], (n, 1))
        d_lo, d_hi = -rng.uniform(0.05, 0.3, 1), rng.uniform(0.05, 0.3, 1)
        dyn_kw = dict(Gd=Gd_fn, d_lo=d_lo, d_hi=d_hi)
        p["d_lo"], p["d_hi"] = d_lo, d_hi
    params = {k: f32(v) for k, v in p.items() if k not in ("d_lo", "d_hi")}
    dynamics = rc.ControlAffineDynamics(f0_tv if tv else f0_ti, G_tv if tv else G_ti, -umax, umax,
                                        params=params, **dyn_kw)
    numbers = dict(p, umax=umax)

    # the law: a stabilising linear part (the control opposes the drift) and a kind-specific term
    sgn = np.sign(B.T)  # (m, n)
    K = sgn * rng.uniform(0.5, 2.0, (m, n))
    law = kinds["law"]
    if law in _LAW_FN:
        q = {"K": K}
        if law == "monotone_linear":
            q["k0"] = rng.uniform(-0.1, 0.1, m)
        elif law == "monotone_tanh":
            q["s"] = rng.uniform(0.8, 2.0, m)
        elif law == "sin":
            q.update(c=rng.uniform(0.3, 1.0, m), w=rng.uniform(2.0, 6.0))
        elif law == "pwl":
            q.update(c=rng.uniform(0.5, 1.5, m), th=rng.uniform(-0.5, 0.5), r=rng.uniform(0.3, 1.5))
        elif law == "lookup":
            q.update(c=rng.uniform(0.3, 1.0, m), vals=rng.normal(0.0, 1.0, LOOKUP_N))
        elif law == "square":
            q["c"] = rng.uniform(-0.8, 0.8, m)
        controller = rc.AnalyticController(_LAW_FN[law], monotone=law.startswith("monotone"),
                                           params={k: f32(v) for k, v in q.items()}, name=law)
        pi = _twin_law(law, q)
        numbers.update({f"law_{k}": v for k, v in q.items()})
    elif law == "table":
        tg = rc.Grid([-4.0] * n, [4.0] * n, [33] if n == 1 else [17, 17])
        X = np.asarray(tg.states(np.float64)).reshape(-1, n)
        vals = (-(X @ K.T) + rng.normal(0.0, 0.3, (X.shape[0], m))).reshape(tg.shape + (m,))
        controller = rc.TabulatedController(tg, vals.astype(np.float32), name="random table")
        table = np.asarray(controller.table, float)
        interp = RegularGridInterpolator(tuple(np.asarray(a, float) for a in tg.axes), table, method="linear",
                                         bounds_error=False, fill_value=np.nan)
        pi = lambda xh: interp(np.asarray(xh, float)[None])[0]
        numbers.update(table_K=K, table_grid=tg.describe())
    else:
        h = 8
        W1, b1 = rng.normal(0.0, 1.0, (h, n)), rng.normal(0.0, 0.5, h)
        W2, b2 = rng.normal(0.0, 0.5, (m, h)), rng.normal(0.0, 0.1, m)
        weights = [(W1.astype(np.float32), b1.astype(np.float32)), (W2.astype(np.float32), b2.astype(np.float32))]
        controller = rc.MLPController(weights, (kinds["activation"], "identity"), n, name=f"mlp-{kinds['activation']}")
        pi = _twin_mlp(weights, kinds["activation"])
        numbers.update(W1=W1, b1=b1, W2=W2, b2=b2)

    # the error bound
    bound = kinds["bound"]
    if bound == "box":
        eb = rng.uniform(0.05, 0.3, n)
        if n == 2 and rng.random() < 0.25:
            eb[int(rng.integers(2))] = 0.0  # a component perceived exactly
        error = rc.BoxError(eb)
        ebar = lambda t, eb=eb: eb.copy()
        numbers["ebar"] = eb
    elif bound in ("growing", "growing_start"):
        rate = rng.uniform(0.1, 0.6, n)
        start = float(rng.uniform(-0.3 * T, 0.6 * T)) if bound == "growing_start" else 0.0
        error = rc.GrowingBoxError(rate, start) if bound == "growing_start" else rc.GrowingBoxError(rate)
        ebar = lambda t, rate=rate, start=start: rate * max(float(t) - start, 0.0)
        numbers.update(rate=rate, start=start)
    else:
        b0, b1 = rng.uniform(0.02, 0.1, n), rng.uniform(0.05, 0.25, n)
        error = _bump(b0, b1, T)
        ebar = lambda t, b0=b0, b1=b1: b0 + b1 * (4.0 * float(t) * (T - float(t)) / (T * T))
        numbers.update(bump_b0=b0, bump_b1=b1)

    ebar_x = lambda X, t, ebar=ebar: np.broadcast_to(np.asarray(ebar(t), float), np.shape(X)).copy()
    sb = kinds["state_bound"]
    if sb is not None:
        # after every main draw (r and the states follow): the seed's other numbers stay as they were
        error, ebar_x, extra = _state_bound(sb, n, np.random.default_rng([seed, 3]))
        ebar = None
        kinds["bound"] = "state"
        numbers.update(extra)

    r = float(rng.uniform(1.2, 1.6))
    grid = rc.Grid([LO] * n, [HI] * n, GRID_NODES[n])
    if beyond:
        numbers.update(c_face=c_face, push=push)

        def failure(x):
            return c_face - x[0]

        l_np = lambda x: float(c_face - x[0])
        # 24 starts, all in the grid and safe for l: 12 spread over it, 12 near the upper x_0
        # face, where the push carries trajectories out of the grid towards x_0 = c
        spread = rng.uniform(-1.9, 1.9, (12, n))
        near = rng.uniform(-1.9, 1.9, (12, n))
        near[:, 0] = rng.uniform(1.4, 1.98, 12)
        states = np.concatenate([spread, near])
    else:
        numbers["r"] = r

        def failure(x):
            return (r * r - jnp.sum(x * x)) / (2.0 * r)

        l_np = lambda x: float((r * r - np.dot(x, x)) / (2.0 * r))
        # 20 starts in the safe set |x| < r (their witnesses need a trajectory, which the replay
        # integrates) and 4 in the rest of the grid (already failed: their own witnesses)
        if n == 1:
            inside = np.linspace(-0.97 * r, 0.97 * r, 20) + rng.uniform(-0.02, 0.02, 20)
            outside = rng.uniform(r + 0.02, 1.95, 4) * rng.choice([-1.0, 1.0], 4)
            states = np.concatenate([inside, outside])[:, None]
        else:
            ang, rad = rng.uniform(0, 2 * np.pi, 20), r * np.sqrt(rng.uniform(0.0, 0.97, 20))
            inside = np.stack([rad * np.cos(ang), rad * np.sin(ang)], -1)
            outside = rng.uniform(-1.95, 1.95, (64, 2))
            outside = outside[np.linalg.norm(outside, axis=1) > r][:4]
            states = np.concatenate([inside, outside])
    # verify's control-set times where the (effective) bound varies in time: a time-only bound
    # other than a box, the "fn" state bound, or the sampled-data bound of time-varying dynamics
    varies = (bound != "box" and sb is None) or sb == "fn" or (kinds["period"] is not None and tv)
    cs_times = np.linspace(0.0, T, 11) if varies else None
    twin = Twin(_twin_dynamics(p, tv), pi, ebar, l_np, ebar_x)
    return Problem(int(seed), kinds, tuple(sorted(forced)), numbers, grid, dynamics, controller, error, failure,
                   float(T), states.astype(np.float32), cs_times, twin)


def twin_bound(problem: Problem, ts, X=None) -> np.ndarray:
    """From the twin: without X, ebar at forward times ts (k,) -> (k, n) (time-only bounds);
    with states X (N, n), ebar(X, t) at the one time ts -> (N, n)."""
    if X is not None:
        return np.asarray(problem.twin.ebar_x(np.atleast_2d(np.asarray(X, float)), float(ts)), float)
    if problem.twin.ebar is None:
        raise ValueError("a state-dependent bound: give the states X")
    return np.stack([np.asarray(problem.twin.ebar(t), float) for t in np.atleast_1d(ts)])


def _state_bound(kind: str, n: int, rng):
    """(library bound, twin ebar_x(X, t), numbers) of a state-dependent bound kind."""
    f32 = lambda a: jnp.asarray(np.asarray(a, float), jnp.float32)
    if kind == "fn":
        b0, b1 = rng.uniform(0.03, 0.12, n), rng.uniform(0.01, 0.06, n)
        a, w = float(rng.uniform(0.0, 0.5)), float(rng.uniform(3.0, 9.0))
        b0j, b1j = f32(b0), f32(b1)

        def fn(x, t):  # smooth in x: a held error's admissibility does not hinge on a kink
            return b0j + b1j * (x[0] * x[0]) * (1.0 + a * jnp.sin(w * t))

        fn.__qualname__ = f"state_fn(b0={np.round(b0, 4).tolist()}, b1={np.round(b1, 4).tolist()}, a={a:.4f})"
        error = StateDependentError(fn, [-STATE_DOMAIN] * n, [STATE_DOMAIN] * n)

        def ebar_x(X, t):
            inside = np.all(np.abs(X) <= STATE_DOMAIN, axis=-1, keepdims=True)
            return np.where(inside, b0 + b1 * X[:, :1] ** 2 * (1.0 + a * np.sin(w * t)), 0.0)

        return error, ebar_x, {"sb_b0": b0, "sb_b1": b1, "sb_a": a, "sb_w": w}
    if kind == "grid":
        lo, hi, N = BOUND_GRID
        bg = rc.Grid([lo] * n, [hi] * n, [N] * n)
        vals = rng.uniform(0.02, 0.22, (N,) * n + (n,))
        error = GridError(bg, vals.astype(np.float32))
        v32 = np.asarray(error.values, float)[0]
        axes = tuple(np.asarray(a, float) for a in bg.axes)
        interps = [RegularGridInterpolator(axes, v32[..., j], method="linear", bounds_error=False, fill_value=0.0)
                   for j in range(n)]

        def ebar_x(X, t):
            return np.stack([f(X) for f in interps], -1)

        return error, ebar_x, {"sb_grid_values": vals}
    boxes = rng.uniform(0.03, 0.22, (len(REGION_EDGES) + 1, n))
    error = RegionError((0,), (REGION_EDGES,), boxes.astype(np.float32))
    b32 = np.asarray(error.boxes, float)

    def ebar_x(X, t):  # a state on an edge belongs to the bin above it
        return b32[np.searchsorted(np.asarray(REGION_EDGES), X[:, 0], side="right")]

    return error, ebar_x, {"sb_region_boxes": boxes}


def controls(problem: Problem, xhat) -> np.ndarray:
    """The library's clip(pi(x_hat)) for estimates (..., n) -> (..., m), float32 as the library
    evaluates it (the reference the control sets must contain)."""
    xh = jnp.asarray(np.asarray(xhat, np.float32))
    u = np.asarray(problem.controller(xh), float)
    return np.clip(u, problem.u_lo, problem.u_hi)
