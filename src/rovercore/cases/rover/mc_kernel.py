"""Monte Carlo rollouts compiled for CPUs (numba): a table controller on the Dubins car among discs.

Why hand-written: on a CPU, XLA runs ``falsify.monte_carlo``'s vmapped closed-loop step as
a chain of whole-batch loops with scalar gathers for the table lookup, so the paper's
default Monte Carlo (100 x 100 states x 10^4 samples x 500 pieces) takes hours there. No
installable library runs a closed-loop Monte Carlo of a tabulated controller; numba
compiles this one. Each block of ``LANES`` rollouts (samples of one state, close together
in the table) advances in phases (errors, then per integrator stage the table lookup and
the stage's slope, then the discs), each a loop over the block that LLVM can vectorise.
JAX remains the reference, the path for every other problem and the one on GPUs.

The model is the loop ``verify()`` analyses, as ``falsify.monte_carlo`` simulates it:

    x' = (v cos theta, v sin theta, w),  w = clip(table(x(t) + e_k), u_lo, u_hi)  on piece k,

e_k constant over piece k (length dt_k; the last may be shorter so that the pieces end at
the horizon), drawn from the counter hash (seed, state id, sample j, piece k) of
``falsify.monte_carlo``'s stream: e_k = u * ebar_k, u uniform on [-1, 1), ebar_k the
caller's admissible bound over the whole piece (``perception.error_inf``). One
classical RK4 step per piece, w re-evaluated at each of its four stages (the control is
not held over the piece); the Dubins car is time-invariant, so the stages' times do not
enter. l = min over the discs at the piece ends t_0 .. t_K. The table interpolant is
multilinear (blend x, then y, then theta, as ``Grid.interpolate_one``), periodic in theta.
A rollout whose estimate leaves the table's domain on a non-periodic axis at any stage
stops counting from that piece on (the JAX path's NaN from there on). Arithmetic is
float64 on the float32 table (JAX's is float32 throughout), and the cos / sin of a stage's
heading is the piece start's rotated by the stage's small angle (the piece start's is
advanced by each step's angle the same way; series exact to float64 rounding for
|w| dt <= 0.1, checked by ``unsupported_reason``); the difference from the
JAX path is float32 rounding along a switching law, small. ``falsify.monte_carlo``
therefore replays each state's chosen sample through its own simulation and reports that.

Speed bound (``speed_bound=True``): every RK4 stage moves the position at speed |v| (its
slope is v (cos, sin) of the stage's heading), and a step's displacement is a convex
combination of those slopes times dt_k, so it is at most |v| dt_k; l is 1-Lipschitz in
the position (``failure_sets.Discs``). So a rollout with l > |v| * (the pieces left, in s)
can no longer fail, and one with l <= 0 already has. Every ``_CHECK_EVERY`` pieces a block
drops the discs none of its live, unfailed rollouts can still reach, and stops when each
rollout has failed, can no longer fail, or stopped counting. Whether a rollout fails is
unchanged; its minimum is then taken up to the stop and over the discs it could still
reach (>= the full rollout's; the chosen sample is replayed in full).

Importing this module registers ``KERNEL`` (``NumbaKernel``, name "numba") with
``falsify.backends``; ``falsify.monte_carlo(backend="numba")`` and "auto" then find it.
"""

from __future__ import annotations

import importlib.util
import threading

import jax
import numpy as np

from ...controllers import TabulatedController
from ...failure_sets import Discs
from ...falsify.backends import register_kernel
from ...systems import is_dubins_car

__all__ = ["available", "unsupported_reason", "minima", "piece_lengths", "LANES", "NumbaKernel", "KERNEL"]

LANES = 32
"""Rollouts advanced together (one vectorised inner loop): the samples per block."""
_CHECK_EVERY = 8  # pieces between speed-bound checks (a block stops at the first check it passes)
_MAX_TURN = 0.1  # |w| dt (rad) up to which the kernel's rotation series are exact in float64


def _numba_installed() -> bool:
    return importlib.util.find_spec("numba") is not None


def available() -> bool:
    """numba is installed and JAX computes on the CPU (elsewhere the JAX program is the fast one)."""
    return _numba_installed() and jax.default_backend() == "cpu"


def unsupported_reason(dynamics, controller, failure, dt) -> str | None:
    """None when the kernel implements this problem with pieces of length dt (s; a float or a
    (K,) array of piece lengths), else why not (for errors)."""
    if not is_dubins_car(dynamics) or dynamics.Gd is not None:
        return "the dynamics is not the Dubins car (rovercore.systems.dubins_car)"
    if not isinstance(controller, TabulatedController) or controller.m != 1 or controller.grid.ndim != 3:
        return "the controller is not a TabulatedController with one control on a 3-D grid"
    if controller.grid.periodic_dims != (2,):
        return "the table's grid is not periodic in theta alone (Grid(..., periodic_dims=2))"
    if not isinstance(failure, Discs):
        return "the failure function is not rovercore.failure_sets.Discs"
    w_max = float(np.max(np.abs(np.concatenate([np.ravel(dynamics.u_lo), np.ravel(dynamics.u_hi)]))))
    h = float(np.max(np.asarray(dt, float)))
    if h * w_max > _MAX_TURN:
        # the stages' rotations are series, exact in float64 for |w| dt <= 0.1
        return f"|w| dt = {h * w_max:.3g} > {_MAX_TURN} (dt = {h} s, |w| <= {w_max} rad/s): a smaller dt"
    return None


def piece_lengths(dt, K: int) -> np.ndarray:
    """The (K,) float64 piece lengths (s) of ``dt``: a float (every piece that long) or a (K,)
    array; each finite and > 0."""
    h = np.asarray(dt, np.float64)
    if h.ndim == 0:
        h = np.full(K, float(h))
    if h.shape != (K,):
        raise ValueError(f"dt must be a float or one length per piece, shape ({K},) like ebar, got shape {h.shape}")
    if not np.all(np.isfinite(h)) or np.any(h <= 0):
        raise ValueError(f"piece lengths dt must be finite and > 0, got min {np.min(h) if K else 'none'}")
    return np.ascontiguousarray(h)


_KERNEL = None


def _kernel():
    """Compile on first use."""
    global _KERNEL
    if _KERNEL is not None:
        return _KERNEL
    from numba import njit, prange  # deferred: numba is optional and slow to import; only this path needs it

    M = np.uint64(0xFFFFFFFF)

    @njit(inline="always")
    def h32(h):
        # falsify.monte_carlo's 32-bit mix (lowbias32) on words held in uint64 (masked after each product)
        h = h ^ (h >> np.uint64(16))
        h = (h * np.uint64(0x7FEB352D)) & M
        h = h ^ (h >> np.uint64(15))
        h = (h * np.uint64(0x846CA68B)) & M
        return h ^ (h >> np.uint64(16))

    @njit(inline="always")
    def pm1(word):
        # falsify.monte_carlo's uniforms: the top 24 bits on [-1, 1); exact in float32 and float64 alike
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

    @njit(inline="always")
    def cos_sin(z):
        """(cos z, sin z) for |z| <= 0.1: the remainders (< z^10 / 10!, z^11 / 11! < 3e-17) are
        below float64 rounding."""
        z2 = z * z
        cz = 1.0 - z2 * (1.0 / 2.0 - z2 * (1.0 / 24.0 - z2 * (1.0 / 720.0 - z2 * (1.0 / 40320.0))))
        sz = z * (1.0 - z2 * (1.0 / 6.0 - z2 * (1.0 / 120.0 - z2 * (1.0 / 5040.0 - z2 * (1.0 / 362880.0)))))
        return cz, sz

    @njit(inline="always")
    def control(xh, yh, th_h, flat, lo, hi, sp, shape, sy, sz_, sxy, u_lo, u_hi):
        """(clip(table interpolant at the estimate), inside the table's x-y domain)."""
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
        return min(max(b0 + ft * (b1 - b0), u_lo), u_hi), in_x & in_y

    # no on-disk cache: the helpers are closure cells of this function, which numba keys by
    # their per-process identity, so a cached kernel would never be found again (a new file
    # per process)
    @njit(parallel=True, fastmath=True)
    def run(states, sids, js, seed, ebar, table, lo, hi, sp, shape, u_lo, u_hi, discs, v, dts, speed_bound):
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
        # the time left after the start of each piece (s), for the speed bound
        left = np.empty(K + 1)
        left[K] = 0.0
        for k in range(K - 1, -1, -1):
            left[k] = left[k + 1] + dts[k]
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
            # the last stage's slope (its heading's cos / sin and w) and the RK4 sums of the slopes
            kc = np.empty(L)
            ks = np.empty(L)
            kw = np.empty(L)
            sc = np.empty(L)
            ss = np.empty(L)
            sw = np.empty(L)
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
                    # each piece moves the position by at most |v| dt_k (module docstring); the
                    # slack covers float64 rounding
                    reach = left[k] * abs(v) * (1.0 + 1e-9) + 1e-9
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
                dt = dts[k]
                word = np.uint64(k * 3)
                e0 = ebar[k, 0]
                e1 = ebar[k, 1]
                e2 = ebar[k, 2]
                # phases over the block, each a loop LLVM can vectorise: errors, the 4 stages, discs
                for q in range(L):
                    w0 = base[q] + word
                    ex[q] = pm1(w0) * e0
                    ey[q] = pm1(w0 + np.uint64(1)) * e1
                    et[q] = pm1(w0 + np.uint64(2)) * e2
                for q in range(L):
                    kc[q] = 0.0
                    ks[q] = 0.0
                    kw[q] = 0.0
                    sc[q] = 0.0
                    ss[q] = 0.0
                    sw[q] = 0.0
                for stage in range(4):
                    # RK4: the stage's state is x + a dt k_prev (a = 0, 1/2, 1/2, 1), its weight 1, 2, 2, 1;
                    # at a = 0 the stage is x itself exactly (cos_sin(0) = (1, 0)), so no branch
                    a = 0.0 if stage == 0 else (1.0 if stage == 3 else 0.5)
                    wt = 1.0 if (stage == 0 or stage == 3) else 2.0
                    for q in range(L):
                        z = a * dt * kw[q]
                        cz, sz = cos_sin(z)
                        cs = c[q] * cz - s[q] * sz
                        sn = s[q] * cz + c[q] * sz
                        w, inside = control(x[q] + a * dt * v * kc[q] + ex[q], y[q] + a * dt * v * ks[q] + ey[q],
                                            th[q] + z + et[q], flat, lo, hi, sp, shape, sy, sz_, sxy, u_lo, u_hi)
                        alive[q] = alive[q] & inside
                        kc[q] = cs
                        ks[q] = sn
                        kw[q] = w
                        sc[q] += wt * cs
                        ss[q] += wt * sn
                        sw[q] += wt * w
                for q in range(L):
                    x[q] = x[q] + dt / 6.0 * (v * sc[q])
                    y[q] = y[q] + dt / 6.0 * (v * ss[q])
                    z = dt / 6.0 * sw[q]
                    th[q] = th[q] + z
                    cz, sz = cos_sin(z)
                    cm = c[q] * cz - s[q] * sz
                    s[q] = s[q] * cz + c[q] * sz
                    c[q] = cm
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


def minima(dynamics, controller, failure, states, sids, js, seed: int, ebar, dt,
           speed_bound: bool = True) -> np.ndarray:
    """Per rollout, the lowest l at the piece ends of the rollout of states[r] (R, 3) with sample
    js[r] of state id sids[r] (R,): (R,) float64.

    ``ebar`` (K, 3): per piece, the admissible error half-widths over the whole piece (the
    caller's ``perception.error_inf`` over [t_k, t_k+1]); ``dt``: the piece lengths (s), a float
    or a (K,) array (the last may be shorter). See the module docstring for the model and
    the speed bound."""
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
    dts = piece_lengths(dt, ebar.shape[0])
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
                      failure.array, float(dynamics.params["v"]), dts, bool(speed_bound))


_LOCK = threading.Lock()


def _table(controller) -> np.ndarray:
    """The controller's table (x, y, theta) with theta wrapped by one node (``Grid.pad_periodic``,
    the layout of ``Grid.interpolate_one``), float32 as stored (read as float64 in the kernel);
    made per call (one copy of the table, nothing kept per controller)."""
    return np.ascontiguousarray(np.asarray(controller.grid.pad_periodic(controller.table), np.float32)[..., 0])


class NumbaKernel:
    """The numba kernel as a ``falsify.backends.MonteCarloKernel``: a TabulatedController with one
    control on a theta-periodic 3-D grid, the Dubins car (``systems.dubins_car``) among
    ``failure_sets.Discs``, |w| dt <= 0.1 rad (module docstring)."""

    name = "numba"
    lanes = LANES
    description = "numba CPU kernel"

    def available(self) -> bool:
        """numba is installed and JAX computes on the CPU."""
        return available()

    def unsupported_reason(self, dynamics, controller, failure, dt) -> str | None:
        """Why the kernel cannot run this problem (numba missing included), or None."""
        why = unsupported_reason(dynamics, controller, failure, dt)
        if why is None and not _numba_installed():
            return "numba is not installed (pip install numba)"
        return why

    def minima(self, dynamics, controller, failure, states, sids, js, seed, ebar, lengths,
               speed_bound=True) -> np.ndarray:
        """min l (R,) float64 per rollout (module function ``minima``; ``lengths`` is its ``dt``)."""
        return minima(dynamics, controller, failure, states, sids, js, seed, ebar, lengths, speed_bound=speed_bound)


KERNEL = NumbaKernel()
"""The kernel this module registers with ``falsify.backends``."""
register_kernel(KERNEL)
