"""The harness's four checks; each returns a list of violations (strings, empty = none).

(a) ``control_set_violations``: boxes of ``rovercore.control_set`` (and the set verify()
    used) at every grid node against clip(pi(x + e)) for e at the corners of ebar(t) and at
    random points inside it, at the slice times and at random instants between them (the
    box the solver reads at instant t is ``ControlSet.at(t)``; the error box is ebar(t)).
(b) ``outside_brt_violations``: states falsified by every falsifier must have V <= margin
    (``falsify.soundness_report``'s own margin rule).
(c) ``replay_violations``: each falsified state's error (and disturbance) signal, replayed
    by ``replay`` below (SciPy's DOP853 on the problem's float64 twin, e and d piecewise
    constant, u = clip(pi(x(t) + e_k)) in the right-hand side), reaches l <= 0, and each
    piece is admissible against ebar sampled densely inside it.
(d) ``value_bound_violations``: every falsifier's signal from every start, replayed on the
    twin (the unbounded space), has min l while in the grid >= V(x0) - (local margin + replay
    margin), and V(x0) <= that margin if it reaches failure anywhere (where V is finite).

The replay follows the contract's loop model: pieces t_k = k dt, K = ceil(T / dt) (1e-9
relative slack), the last piece ending at T exactly. A sampled-data problem (``problem.period``
Δ) replays the zero-order hold: pieces of Δ (the last ending at T), u_k = clip(pi(x(t_k) + e_k))
held over the piece, e_k admissible at the sample (|e_k| <= ebar(x(t_k), t_k)); a continuous
loop under a state-dependent bound has each e_k checked against ebar(x(s), s) at PIECE_SAMPLES
instants s of the twin's own trajectory in its piece.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp

from rovercore import falsify

from soundness_problems import Problem, controls, twin_bound

# float32 rounding: the library evaluates the law and the sets in float32
U_TOL = 1e-5
E_REL = 1e-6  # an error stored in float32 may exceed its float64 bound by an ulp
RTOL, ATOL = 1e-10, 1e-12  # the replay's integration tolerances
PIECE_SAMPLES = 9  # instants per piece at which admissibility is checked


def contract_pieces(horizon: float, dt: float) -> int:
    return int(math.ceil(horizon / dt * (1.0 - 1e-9)))


# ------------------------------------------------------------------------- (a) control sets
def _drift_at(problem: Problem, X, t) -> np.ndarray:
    """max of |f(x, u, d, t)| over the corners of the disturbance box with u = clip(pi(x)) (the
    control of the error-free sample at x, which every bound on the held controls holds), per
    state X (N, n) -> (N, n): a lower bound of the drift term of the sampled-data bound at x."""
    u_lo, u_hi = problem.u_lo, problem.u_hi
    if problem.dynamics.Gd is not None:
        dl, dh = np.asarray(problem.dynamics.d_lo, float), np.asarray(problem.dynamics.d_hi, float)
        ds = np.array(np.meshgrid(*[[a, b] for a, b in zip(dl, dh)], indexing="ij")).reshape(len(dl), -1).T
    else:
        ds = [None]
    out = np.zeros(np.shape(X))
    for i, x in enumerate(np.asarray(X, float)):
        u = np.clip(problem.twin.pi(x), u_lo, u_hi)
        for d in ds:
            out[i] = np.maximum(out[i], np.abs(problem.twin.f(x, t, u, d)))
    return out


def _node_errors(problem: Problem, X, t, rng, corners, random_points: int, neighbours: int, inflate: bool):
    """Errors (N, S, n) at the nodes X (N, n): the corners of the box and random points inside
    it, for the box ebar(t) (time-only bound) or, state-dependent, ebar at the node and at
    ``neighbours`` random states of its neighbourhood (x +- spacing cut at the faces: the states a
    node's set stands for). ``inflate`` (sampled data): each box grown by the period times
    ``_drift_at`` there (what the effective bound holds at least)."""
    N, n = X.shape
    if not problem.state_dependent:
        pts = [X]
    else:
        dx = np.asarray(problem.grid.spacing, float)
        lo, hi = np.asarray(problem.grid.lo, float), np.asarray(problem.grid.hi, float)
        pts = [X] + [np.clip(X + rng.uniform(-1.0, 1.0, X.shape) * dx, lo, hi) for _ in range(neighbours)]
    blocks = []
    for P in pts:
        eb = twin_bound(problem, t, P) if problem.state_dependent else np.broadcast_to(twin_bound(problem, t)[0],
                                                                                      (N, n))
        if inflate:
            eb = eb + problem.period * _drift_at(problem, P, t)
        units = np.concatenate([np.broadcast_to(corners, (N,) + corners.shape),
                                rng.uniform(-1.0, 1.0, (N, random_points, n))], axis=1)
        blocks.append(units * eb[:, None, :])
    return np.concatenate(blocks, axis=1).astype(np.float32)


def control_set_violations(problem: Problem, cs, label: str, seed: int, random_instants: int = 4,
                           random_points: int = 6, neighbours: int = 2, inflate: bool = False) -> list[str]:
    """clip(pi(x + e)) in cs.at(t) at every node x, for e in the box ebar(t) (state-dependent:
    ebar at the node and at random states of its neighbourhood; ``inflate``: grown by the drift
    over one period, for a sampled-data verification's set)."""
    rng = np.random.default_rng(seed)
    T, n = problem.horizon, problem.n
    X = np.asarray(problem.grid.states(np.float32), np.float32).reshape(-1, n)
    times = np.asarray(cs.times, float)
    if times.size > 1 and (abs(times[0]) > 1e-6 or abs(times[-1] - T) > 1e-6):
        return [f"{label}: slice times {times.tolist()} do not start at 0 and reach the horizon {T} s "
                "(contract 4: times must start at 0 and reach the horizon)"]
    ts = np.unique(np.concatenate([np.clip(times, 0.0, T), rng.uniform(0.0, T, random_instants), [T]]))
    corners = np.array(np.meshgrid(*[[-1.0, 1.0]] * n, indexing="ij")).reshape(n, -1).T  # (2^n, n)
    out = []
    for t in ts:
        lo, hi = (np.asarray(a, float).reshape(-1, problem.u_lo.size) for a in cs.at(float(t)))
        E = _node_errors(problem, X.astype(float), float(t), rng, corners, random_points, neighbours, inflate)
        u = controls(problem, X[:, None, :] + E)  # (N, S, m)
        tol = U_TOL * np.maximum(1.0, np.abs(u))
        excess = np.maximum(lo[:, None, :] - u, u - hi[:, None, :]) - tol  # > 0: outside the box
        bad = excess > 0
        if bad.any():
            i, s, j = np.unravel_index(int(np.argmax(excess)), excess.shape)
            out.append(f"{label}: at t = {t:.4f} s, {int(bad.any(axis=(1, 2)).sum())} of {len(X)} nodes have "
                       f"controls outside their box; worst: node x = {X[i].tolist()}, e = {E[i, s].tolist()} "
                       f"(sample {s}), u_{j} = {u[i, s, j]:.6g} not in "
                       f"[{lo[i, j]:.6g}, {hi[i, j]:.6g}] (exact label: {cs.exact})")
    return out


# ------------------------------------------------------------------------- (b) BRT
def outside_brt_violations(problem: Problem, ver, runs: dict) -> list[str]:
    out = []
    for name, res in runs.items():
        rep = falsify.soundness_report(ver, res)
        if rep["falsified_outside_brt"] != 0:
            v = np.asarray(ver.at(res.states, 0.0, out_of_bounds="nan"))
            idx = np.flatnonzero(np.asarray(res.falsified) & (v > 0))
            ex = ", ".join(f"x0 = {res.states[i].tolist()} (min l {float(res.min_l[i]):.4g}, V {v[i]:.4g})"
                           for i in idx[:3])
            out.append(f"{name}: {rep['falsified_outside_brt']} falsified states outside the BRT beyond the "
                       f"margin (max margin {rep['margin']:.4g}, answer {ver.description.get('answer')}): {ex}")
    return out


# ------------------------------------------------------------------------- (c) replay
def piece_edges(problem: Problem, K: int, dt: float) -> np.ndarray:
    """t_0 .. t_K (s) of K pieces of length dt (the period in a sampled-data problem), the last
    ending at T when K is the contract's count."""
    T = problem.horizon
    edges = np.minimum(np.arange(K + 1) * dt, T)
    edges[-1] = T if K == contract_pieces(T, dt) else edges[-1]
    return edges


def replay(problem: Problem, x0, errors, disturbances, dt: float, interior: int = 4, path: list | None = None,
           samples: list | None = None):
    """Replay one witness on the twin: returns (min l over piece ends and ``interior`` instants
    inside every piece, the same over piece ends only, edges of the pieces).

    errors (K, n), disturbances (K, k) or None (no disturbance acts). ``path``, if given, gets
    every sampled state (n,) appended in time order (x0 first); ``samples``, if given, gets
    (k, t, x) for every instant sampled in piece k, its start included. A sampled-data problem
    (``problem.period``) replays the zero-order hold: pieces of the period, u held at
    clip(pi(x(t_k) + e_k)); ``dt`` is then ignored.
    """
    T = problem.horizon
    K = errors.shape[0]
    period = problem.period
    edges = piece_edges(problem, K, dt if period is None else period)
    x = np.asarray(x0, float)
    f, pi, l = problem.twin.f, problem.twin.pi, problem.twin.l
    u_lo, u_hi = problem.u_lo, problem.u_hi
    l_ends = [l(x)]
    l_all = [l(x)]
    if path is not None:
        path.append(x.copy())
    for k in range(K):
        t0, t1 = float(edges[k]), float(edges[k + 1])
        if t1 <= t0:
            break
        e = np.asarray(errors[k], float)
        d = None if disturbances is None else np.asarray(disturbances[k], float)
        if period is None:
            rhs = lambda t, y: f(y, t, np.clip(pi(y + e), u_lo, u_hi), d)
        else:  # the zero-order hold: the control of the sample at t_k, held
            u_k = np.clip(pi(x + e), u_lo, u_hi)
            rhs = lambda t, y: f(y, t, u_k, d)
        sol = solve_ivp(rhs, (t0, t1), x, method="DOP853", rtol=RTOL, atol=ATOL,
                        t_eval=np.linspace(t0, t1, interior + 2))
        if not sol.success or not np.all(np.isfinite(sol.y)):
            return float("nan"), float("nan"), edges
        if samples is not None:
            samples.extend((k, float(tt), y.copy()) for tt, y in zip(sol.t, sol.y.T))
        x = sol.y[:, -1]
        l_ends.append(l(x))
        l_all.extend(l(y) for y in sol.y.T)
        if path is not None:
            path.extend(sol.y.T[1:])
    return float(min(l_all)), float(min(l_ends)), edges


def _admissibility(problem: Problem, errors, disturbances, edges, samples=None) -> list[str]:
    """Each piece's e_k inside ebar at PIECE_SAMPLES instants of its piece (a sampled-data
    problem: at its sample t_k only); d_k in its box. A state-dependent bound reads ebar at the
    twin's states: ``samples`` (k, t, x) from ``replay`` (PIECE_SAMPLES instants a piece)."""
    out = []
    worst = None
    by_piece = {}
    for k, t, x in samples or ():
        by_piece.setdefault(k, []).append((t, x))
    for k in range(len(edges) - 1):
        t0, t1 = float(edges[k]), float(edges[k + 1])
        if problem.state_dependent:
            pts = by_piece.get(k, [])
            if not pts:
                continue  # the replay stopped before this piece (a NaN replay is reported apart)
            if problem.period is not None:
                pts = pts[:1]  # the sample
            eb = np.min([twin_bound(problem, t, x[None])[0] for t, x in pts], axis=0)
        elif problem.period is not None:
            eb = twin_bound(problem, [t0])[0]
        else:
            eb = twin_bound(problem, np.linspace(t0, t1, PIECE_SAMPLES)).min(0)
        excess = np.abs(np.asarray(errors[k], float)) - (eb * (1.0 + E_REL) + 1e-12)
        if np.any(excess > 0) and (worst is None or excess.max() > worst[0]):
            worst = (float(excess.max()), k, t0, t1, np.asarray(errors[k], float).tolist(), eb.tolist())
    if worst is not None:
        out.append(f"error piece {worst[1]} on [{worst[2]:.4f}, {worst[3]:.4f}] s is {worst[4]} but ebar's "
                   f"minimum over the piece is {worst[5]} (excess {worst[0]:.3g}; contract 2: |e_k| <= "
                   "error_inf over the piece)")
    if disturbances is not None and problem.dynamics.Gd is not None:
        dl, dh = np.asarray(problem.dynamics.d_lo, float), np.asarray(problem.dynamics.d_hi, float)
        dd = np.asarray(disturbances, float)
        if np.any(dd < dl - 1e-6 * np.abs(dl)) or np.any(dd > dh + 1e-6 * np.abs(dh)):
            out.append(f"disturbance leaves [{dl.tolist()}, {dh.tolist()}]: range {dd.min()}..{dd.max()}")
    return out


def witnesses(res, max_replays: int, rng) -> np.ndarray:
    """Which falsified states to replay: those with l(x0) > 0 (a start already in failure is
    its own witness), the ones with the largest min_l (the closest calls) first, then random."""
    fals = np.flatnonzero(np.asarray(res.falsified))
    if fals.size <= max_replays:
        return fals
    order = fals[np.argsort(-np.asarray(res.min_l)[fals])]
    close = order[:max_replays // 2]
    rest = rng.choice(order[max_replays // 2:], max_replays - close.size, replace=False)
    return np.concatenate([close, rest])


def replay_violations(problem: Problem, runs: dict, max_replays: int = 6, seed: int = 0) -> tuple[list[str], int]:
    """Violations of (c) and the number of witnesses replayed."""
    rng = np.random.default_rng(seed)
    out, replayed = [], 0
    T = problem.horizon
    for name, res in runs.items():
        fals = np.flatnonzero(np.asarray(res.falsified))
        if fals.size == 0:
            continue
        errors = np.asarray(res.errors)
        if errors.ndim != 3 or errors.shape[0] != len(res.states):
            out.append(f"{name}: {fals.size} falsified states but no error signals to replay "
                       f"(errors shape {errors.shape})")
            continue
        piece = res.dt if problem.period is None else problem.period
        K, Kc = errors.shape[1], contract_pieces(T, piece)
        if K != Kc:
            out.append(f"{name}: signals have {K} pieces of {piece} s; the horizon {T} s needs "
                       f"ceil(T / piece) = {Kc} (contract 2: the last piece ends at T)")
        if getattr(res, "controller_period", None) != problem.period:
            out.append(f"{name}: the falsifier simulated controller_period {getattr(res, 'controller_period', None)}, "
                       f"the problem's is {problem.period}")
        dist = getattr(res, "disturbances", None)
        has_d = problem.dynamics.Gd is not None
        if has_d and (dist is None or np.asarray(dist).ndim != 3):
            # the library's rollouts without a disturbance signal drop Gd d, i.e. d = 0 (inside
            # every generated box); noted so the coordinator knows what was replayed
            dist = np.zeros((len(res.states), K, int(np.asarray(problem.dynamics.d_lo).size)))
            out_note = f"{name}: no disturbance signals (contract 3: Falsification.disturbances); replayed with d = 0"
        else:
            out_note = None
        confirmed = getattr(res, "confirmed", None)
        for b in witnesses(res, max_replays, rng):
            x0 = np.asarray(res.states[b], float)
            e = errors[b]
            d = np.asarray(dist)[b] if has_d else None
            edges = piece_edges(problem, K, piece)
            samples = [] if problem.state_dependent else None
            if problem.twin.l(x0) <= 0 and samples is None:
                m_all = m_end = problem.twin.l(x0)
            else:  # a state-dependent bound needs the trajectory for admissibility, even from failure
                m_all, m_end, _ = replay(problem, x0, e, d, res.dt, interior=PIECE_SAMPLES - 2, samples=samples)
                if problem.twin.l(x0) <= 0:
                    m_all = m_end = min(m_all, problem.twin.l(x0))
                else:
                    replayed += 1
            probs = _admissibility(problem, e, d, edges, samples)
            if not (m_all <= 0):
                rl = getattr(res, "replay_min_l", None)
                probs.append(f"replay min l = {m_all:.6g} > 0 (piece ends {m_end:.6g}); the falsifier "
                             f"reported min l {float(res.min_l[b]):.6g}"
                             + ("" if rl is None else f", its replay {float(np.asarray(rl)[b]):.6g}")
                             + ("" if confirmed is None else f", confirmed {bool(np.asarray(confirmed)[b])}"))
            if probs:
                out.append(f"{name}: witness from x0 = {x0.tolist()}: " + "; ".join(probs)
                           + (f" [{out_note}]" if out_note else ""))
    return out, replayed


# ------------------------------------------------------------------------- (d) V bounds min l
def local_margin(ver, states) -> np.ndarray:
    """soundness_report's margin rule at the states (B, n) -> (B,): one cell diagonal times
    |grad V| (V's node gradient at t = 0 interpolated there); 0 where there is no gradient."""
    from rovercore.value import node_gradient

    vf = ver.value
    g = np.asarray(vf.grid.interpolate(node_gradient(vf.grid, np.asarray(vf._slice(-ver.horizon))),
                                       np.asarray(states, np.float32), out_of_bounds="nan"))
    m = math.hypot(*vf.grid.spacing) * np.linalg.norm(g, axis=-1)
    return np.where(np.isfinite(m), m, 0.0)


def value_bound_violations(problem: Problem, ver, runs: dict, interior: int = 2) -> tuple[list[str], int]:
    """(d): V(x0) bounds from below what every admissible trajectory from x0 does. Each
    falsifier's signal from each start is replayed on the twin, on the unbounded space, and
    wherever V(x0) is finite it must satisfy, with margin = the local margin (soundness_report's
    rule) + the falsifier's replay margin:

    - V(x0) <= m_in + margin, m_in = min l over the samples before the trajectory first leaves
      the grid (all of them if it stays): the grid's problem sees that part of the trajectory,
      whatever it does on leaving, so V is a lower bound of it;
    - V(x0) <= margin if the unbounded trajectory reaches min l <= -replay margin, inside the
      grid or beyond it: a state whose trajectory fails is in the BRT, whatever the grid's
      boundary rule (this is what outside="exit" breaks).

    Beyond the grid V bounds no l (the grid does not see it), so no quantitative bound there.
    Every start is replayed on the twin (the library's ``replay_min_l`` is NaN where the
    falsifier saw no candidate, and the twin shares no code with it); a replay that fails (NaN)
    is reported. Exits are detected at the samples (``interior`` per piece): an exit and return
    between two samples is missed. Returns the violations and the (falsifier, start) pairs
    compared."""
    out, compared = [], 0
    lo, hi = np.asarray(problem.grid.lo, float), np.asarray(problem.grid.hi, float)
    v = np.asarray(ver.at(np.asarray(problem.states, np.float32), 0.0, out_of_bounds="nan"), float)
    margin = local_margin(ver, problem.states)
    for name, res in runs.items():
        errors = np.asarray(res.errors)
        if errors.ndim != 3 or errors.shape[0] != len(res.states):
            out.append(f"{name}: no error signals for the {len(res.states)} starts (errors shape {errors.shape})")
            continue
        if not np.allclose(np.asarray(res.states, float), np.asarray(problem.states, float)):
            out.append(f"{name}: the falsifier's states are not the problem's")
            continue
        has_d = problem.dynamics.Gd is not None
        dist = getattr(res, "disturbances", None)
        if has_d and (dist is None or np.asarray(dist).ndim != 3):
            dist = np.zeros((len(res.states), errors.shape[1], int(np.asarray(problem.dynamics.d_lo).size)))
        rm = float(getattr(res, "replay_margin", 0.0))
        worst = []
        for b in np.flatnonzero(np.isfinite(v)):
            x0 = np.asarray(res.states[b], float)
            d = np.asarray(dist)[b] if has_d else None
            path = []
            m_all, _, _ = replay(problem, x0, errors[b], d, res.dt, interior=interior, path=path)
            compared += 1
            if not np.isfinite(m_all):
                worst.append((np.inf, f"x0 = {x0.tolist()}: the twin's replay failed (NaN)"))
                continue
            X = np.asarray(path)
            off = np.flatnonzero(np.any((X < lo) | (X > hi), axis=1))
            inside = X if off.size == 0 else X[:off[0]]
            m_in = min(problem.twin.l(y) for y in inside) if len(inside) else np.inf
            tol = margin[b] + rm
            where = "stays in the grid" if off.size == 0 else "leaves the grid"
            gap_in = v[b] - tol - m_in  # > 0: a trajectory inside the grid below the lower bound
            gap_fail = (v[b] - tol) if m_all <= -rm else -np.inf  # > 0: a failing trajectory from V > 0
            if gap_in > 0:
                worst.append((gap_in, f"x0 = {x0.tolist()} ({where}): min l in the grid {m_in:.5g} < V {v[b]:.5g} "
                                      f"- margin {tol:.4g} (by {gap_in:.4g})"))
            elif gap_fail > 0:
                worst.append((gap_fail, f"x0 = {x0.tolist()} ({where}): the unbounded replay fails (min l "
                                        f"{m_all:.5g}; in the grid {m_in:.5g}) but V = {v[b]:.5g} > margin {tol:.4g} "
                                        f"(falsifier min l {float(res.min_l[b]):.5g})"))
        if worst:
            worst.sort(key=lambda w: -w[0])
            out.append(f"{name}: {len(worst)} of {int(np.isfinite(v).sum())} starts go below V beyond the margin "
                       f"(answer {ver.description.get('answer')}; outside rule "
                       f"{ver.description.get('outside', {}).get('rule')}); worst: "
                       + "; ".join(w[1] for w in worst[:3]))
    return out, compared
