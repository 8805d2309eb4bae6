"""Monte Carlo rollouts compiled for CPUs (numba): a table controller on the Dubins car among discs.

Why hand-written: on a CPU, XLA runs ``falsify.monte_carlo``'s vmapped closed-loop step as
a chain of whole-batch loops with scalar gathers for the table lookup, about 10^7 steps/s
on 2 cores, so the paper's default Monte Carlo (100 x 100 states x 10^4 samples x 500
steps) takes about an hour. No installable library runs a closed-loop Monte Carlo of a
tabulated controller; numba compiles this one. Each block of ``LANES`` rollouts (samples
of one state, close together in the table) advances in phases (errors, table lookup,
step, discs), each a loop over the block that LLVM can vectorise. JAX remains the
reference, the path for every other problem and the one on GPUs.

The model is ``falsify.monte_carlo``'s: the error of (state id, sample j, step k) comes from
the same counter hash (seed, id, j, k), e_k = u * ebar_k with u uniform on [-1, 1);
x_hat = x + e; w = clip(multilinear table interpolant at x_hat, u_lo, u_hi); the exact arc
over dt; l = min over the discs. A rollout whose estimate leaves the table's domain on a
non-periodic axis stops counting (the JAX path's NaN from there on). Differences, both
small (about 1e-5 m in a rollout's minimum, more where the law switches): float64
arithmetic on the float32 table (JAX's is float32 throughout), and the heading's cos/sin
advanced by exact rotations. ``falsify.monte_carlo`` therefore replays each state's chosen
sample through the shared float32 ``simulate`` and reports that value.

Speed bound (``speed_bound=True``): the Dubins car moves at v and l is 1-Lipschitz in the
position (``failure_sets.Discs``), so a rollout with l > v * (time left) can no longer
fail, and one with l <= 0 already has. Every ``_CHECK_EVERY`` steps a block drops the
discs none of its live, unfailed rollouts can still reach, and stops when each rollout
has failed, can no longer fail, or stopped counting. Whether a rollout fails is unchanged;
its minimum is then taken up to the stop and over the discs it could still reach (>= the
full rollout's; the chosen sample is replayed in full). About 40 % less work on the
rover's theta = 0 slice.
"""

from __future__ import annotations

import threading

import numpy as np

__all__ = ["available", "unsupported_reason", "minima", "LANES"]

LANES = 32  # rollouts advanced together (one vectorised inner loop)
_CHECK_EVERY = 8  # steps between speed-bound checks (a block stops at the first check it passes)


def available() -> bool:
    """numba is installed and JAX computes on the CPU (elsewhere the JAX program is the fast one)."""
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    import jax

    return jax.default_backend() == "cpu"


def unsupported_reason(dynamics, controller, failure, dt: float) -> str | None:
    """None when the kernel implements this problem with step dt (s), else why not (for errors)."""
    from . import systems
    from .controllers.tabulated import TabulatedController
    from .failure_sets import Discs

    if dynamics.exact_step is not systems._dubins_exact_step or dynamics.Gd is not None:
        return "the dynamics is not the Dubins car (rovercore.systems.dubins_car)"
    if not isinstance(controller, TabulatedController) or controller.m != 1 or controller.grid.ndim != 3:
        return "the controller is not a TabulatedController with one control on a 3-D grid"
    if controller.grid.periodic_dims != (2,):
        return "the table's grid is not periodic in theta alone (Grid(..., periodic_dims=2))"
    if not isinstance(failure, Discs):
        return "the failure function is not rovercore.failure_sets.Discs"
    w_max = float(np.max(np.abs(np.concatenate([np.ravel(dynamics.u_lo), np.ravel(dynamics.u_hi)]))))
    if 0.5 * dt * w_max > 0.05:
        # the arc's sinc and the rotation are series, exact in float64 for |w dt / 2| <= 0.05
        return f"|w| dt / 2 = {0.5 * dt * w_max:.3g} > 0.05 (dt = {dt} s): a smaller dt"
    return None


_KERNEL = None


def _kernel():
    """Compile on first use (numba is imported only when this path runs)."""
    global _KERNEL
    if _KERNEL is not None:
        return _KERNEL
    import numba
    from numba import njit, prange

    M = np.uint64(0xFFFFFFFF)

    @njit(inline="always")
    def h32(h):
        # falsify._hash32 on 32-bit words held in uint64 (masked after each product)
        h = h ^ (h >> np.uint64(16))
        h = (h * np.uint64(0x7FEB352D)) & M
        h = h ^ (h >> np.uint64(15))
        h = (h * np.uint64(0x846CA68B)) & M
        return h ^ (h >> np.uint64(16))

    @njit(inline="always")
    def pm1(word):
        # falsify._uniform_pm1: the top 24 bits on [-1, 1); exact in float32 and float64 alike
        return np.float64(h32(word & M) >> np.uint64(8)) * (2.0 / 16777216.0) - 1.0

    @njit(inline="always")
    def axis(x, lo, hi, sp, n):
        """(base node, fraction, inside) of coordinate x on a non-periodic axis (grid._cell)."""
        pos = (x - lo) / sp
        i = min(max(int(np.floor(pos)), 0), n - 2)
        return i, pos - i, (x >= lo) & (x <= hi)

    @njit(inline="always")
    def periodic_axis(x, lo, sp, n):
        """(base node, fraction) on a periodic axis (wrapped into [0, n))."""
        pos = (x - lo) / sp
        pos = pos - n * np.floor(pos / n)
        i = min(max(int(np.floor(pos)), 0), n - 1)
        return i, pos - i

    @njit(inline="always")
    def gap(x, y, discs, i):
        """l of disc i at the position (x, y) (Discs.__call__ for one disc)."""
        return np.sqrt((x - discs[i, 0]) ** 2 + (y - discs[i, 1]) ** 2) - discs[i, 2]

    @njit(parallel=True, fastmath=True, cache=True)
    def run(states, sids, js, seed, ebar, table, lo, hi, sp, shape, u_lo, u_hi, discs, v, dt, speed_bound):
        R = states.shape[0]
        K = ebar.shape[0]
        L = LANES  # a global: a compile-time constant for numba
        nd = discs.shape[0]
        out = np.empty(R)
        blocks = (R + L - 1) // L
        seed_h = (np.uint64(seed) * np.uint64(0x9E3779B9)) & M
        flat = table.ravel()
        sy = table.shape[1]
        sz_ = table.shape[2]
        sxy = sy * sz_
        for b in prange(blocks):
            base = np.empty(L, np.uint64)
            x = np.empty(L)
            y = np.empty(L)
            th = np.empty(L)
            c = np.empty(L)
            s = np.empty(L)
            m = np.empty(L)
            lc = np.empty(L)
            alive = np.ones(L, np.bool_)
            rel = np.arange(nd)  # the discs the block's rollouts are measured against
            nrel = nd
            ex = np.empty(L)
            ey = np.empty(L)
            et = np.empty(L)
            wq = np.empty(L)
            for q in range(L):
                r = min(b * L + q, R - 1)  # a short last block repeats its last rollout
                h = h32((seed_h + np.uint64(sids[r])) & M)
                base[q] = h32(h ^ ((np.uint64(js[r]) * np.uint64(0x85EBCA6B)) & M))
                x[q] = states[r, 0]
                y[q] = states[r, 1]
                th[q] = states[r, 2]
                c[q] = np.cos(th[q])
                s[q] = np.sin(th[q])
                ll = 1e30
                for i in range(nd):
                    ll = min(ll, gap(x[q], y[q], discs, i))
                m[q] = ll
                lc[q] = ll
            for k in range(K):
                if speed_bound and k % _CHECK_EVERY == 0:
                    # chord <= arc = v dt per step; the slack covers float64 rounding
                    reach = (K - k) * abs(v) * dt * (1.0 + 1e-9) + 1e-9
                    done = True
                    for q in range(L):
                        done = done and ((not alive[q]) or m[q] <= 0.0 or lc[q] > reach)
                    if done:
                        break
                    # the discs some rollout still counting and not yet failed can reach (a shrinking list)
                    kept = 0
                    for ii in range(nrel):
                        i = rel[ii]
                        near = False
                        for q in range(L):
                            near = near or (alive[q] and m[q] > 0.0 and gap(x[q], y[q], discs, i) <= reach)
                        if near:
                            rel[kept] = i
                            kept += 1
                    nrel = kept
                word = np.uint64(k * 3)
                e0 = ebar[k, 0]
                e1 = ebar[k, 1]
                e2 = ebar[k, 2]
                # phases over the block, each a loop LLVM can vectorise: errors, table, step, discs
                for q in range(L):
                    w0 = base[q] + word
                    ex[q] = pm1(w0) * e0
                    ey[q] = pm1(w0 + np.uint64(1)) * e1
                    et[q] = pm1(w0 + np.uint64(2)) * e2
                for q in range(L):
                    xh = x[q] + ex[q]
                    yh = y[q] + ey[q]
                    th_h = th[q] + et[q]
                    ix, fx, in_x = axis(xh, lo[0], hi[0], sp[0], shape[0])
                    iy, fy, in_y = axis(yh, lo[1], hi[1], sp[1], shape[1])
                    it, ft = periodic_axis(th_h, lo[2], sp[2], shape[2])
                    # flat offsets of the cell's 8 corners (one gather each)
                    o = (ix * sy + iy) * sz_ + it
                    t000 = np.float64(flat[o])
                    t001 = np.float64(flat[o + 1])
                    t010 = np.float64(flat[o + sz_])
                    t011 = np.float64(flat[o + sz_ + 1])
                    t100 = np.float64(flat[o + sxy])
                    t101 = np.float64(flat[o + sxy + 1])
                    t110 = np.float64(flat[o + sxy + sz_])
                    t111 = np.float64(flat[o + sxy + sz_ + 1])
                    # the JAX interpolant's order: blend x, then y, then theta
                    a00 = t000 + fx * (t100 - t000)
                    a01 = t001 + fx * (t101 - t001)
                    a10 = t010 + fx * (t110 - t010)
                    a11 = t011 + fx * (t111 - t011)
                    b0 = a00 + fy * (a10 - a00)
                    b1 = a01 + fy * (a11 - a01)
                    wq[q] = min(max(b0 + ft * (b1 - b0), u_lo), u_hi)
                    alive[q] = alive[q] & in_x & in_y
                for q in range(L):
                    z = 0.5 * dt * wq[q]
                    z2 = z * z
                    # |z| <= 0.05 (unsupported_reason): the remainders, < z^8 / 40320 < 1e-15, are float64 rounding
                    sinc = 1.0 - z2 * (1.0 / 6.0) + z2 * z2 * (1.0 / 120.0) - z2 * z2 * z2 * (1.0 / 5040.0)
                    cz = 1.0 - z2 * 0.5 + z2 * z2 * (1.0 / 24.0) - z2 * z2 * z2 * (1.0 / 720.0)
                    sz = z * sinc
                    cm = c[q] * cz - s[q] * sz
                    sm = s[q] * cz + c[q] * sz
                    step = v * dt * sinc
                    xn = x[q] + step * cm
                    yn = y[q] + step * sm
                    x[q] = xn
                    y[q] = yn
                    c[q] = cm * cz - sm * sz
                    s[q] = sm * cz + cm * sz
                    th[q] = th[q] + 2.0 * z
                    lc[q] = 1e30
                # the discs outside the loop over rollouts: an inner loop there would keep LLVM
                # from vectorising it
                for ii in range(nrel):
                    i = rel[ii]
                    for q in range(L):
                        lc[q] = min(lc[q], gap(x[q], y[q], discs, i))
                for q in range(L):
                    m[q] = min(m[q], lc[q]) if alive[q] else m[q]
            for q in range(L):
                r = b * L + q
                if r < R:
                    out[r] = m[q]
        return out

    _KERNEL = run
    return run


def minima(dynamics, controller, failure, states, sids, js, seed: int, ebar, dt: float,
           speed_bound: bool = True) -> np.ndarray:
    """Per rollout, the lowest l of the rollout of states[r] (R, 3) with sample js[r] of state id
    sids[r] (R,): (R,) float64. ``ebar`` (K, 3): the error bound per step. See the module
    docstring for the model and the speed bound."""
    why = unsupported_reason(dynamics, controller, failure, dt)
    if why is not None:
        raise ValueError(f"the CPU Monte Carlo kernel cannot run this problem: {why}; use backend='jax'")
    g = controller.grid
    table = _table(controller)
    states = np.ascontiguousarray(states, np.float64)
    if states.ndim != 2 or states.shape[1] != 3:
        raise ValueError(f"states must be (R, 3), got {states.shape}")
    if not np.all(np.isfinite(states)):
        raise ValueError(f"states contain {int((~np.isfinite(states)).any(1).sum())} rows with NaN or inf")
    ebar = np.ascontiguousarray(ebar, np.float64)
    if ebar.ndim != 2 or ebar.shape[1] != 3 or not np.all(np.isfinite(ebar)) or np.any(ebar < 0):
        raise ValueError(f"ebar must be (K, 3), finite and >= 0, got shape {ebar.shape}")
    if not (len(sids) == len(js) == len(states)):
        raise ValueError(f"states, sids and js must have one row per rollout, got {len(states)}, {len(sids)}, {len(js)}")
    kernel = _kernel()
    # numba's default threading layer must not be entered from two threads at once (a Dask
    # worker with several threads): one call at a time per process, each on every core
    with _LOCK:
        return kernel(states, np.ascontiguousarray(sids, np.int64), np.ascontiguousarray(js, np.int64), int(seed),
                     ebar, table, np.asarray(g.lo, float), np.asarray(g.hi, float), np.asarray(g.spacing, float),
                     np.asarray(g.shape, np.int64),
                     float(np.asarray(dynamics.u_lo).ravel()[0]), float(np.asarray(dynamics.u_hi).ravel()[0]),
                     failure.array, float(dynamics.params["v"]), float(dt), bool(speed_bound))


_LOCK = threading.Lock()


def _table(controller) -> np.ndarray:
    """The controller's periodic-padded table (x, y, theta), float32 as stored (read as float64
    in the kernel), kept per controller (``programs.program``'s per-object store)."""
    from .programs import program

    return program("cpu_rollouts_table", (controller,), (),
                   lambda: np.ascontiguousarray(np.asarray(controller._padded, np.float32)[..., 0]))
