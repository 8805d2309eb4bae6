"""Separable sliding-window min/max on grids: the workhorse of control sets.

The error box around a grid node touches a block of table cells whose extent along
each axis depends only on ebar, so "min over the nodes of every touched cell" is a
separable windowed minimum, one pass per axis. Each pass is van Herk / Gil-Werman:
cumulative minima forward and backward inside blocks of the window length, so it
costs O(N) whatever the window size. Written here because no installed package
offers a JAX (jit-able, GPU-ready) windowed min with argmin provenance and
periodic wrap; scipy.ndimage.minimum_filter is NumPy-only and has no argmin.
"""

from __future__ import annotations

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["TableDomainError", "table_domain_error", "window_min_1d", "window_extreme_1d", "axis_windows",
           "windowed_bounds", "variable_window_extremes"]


def _cum(x, axis, reverse, op):
    leaf = jax.tree_util.tree_leaves(x)[0]
    return jax.lax.associative_scan(op, x, axis=axis % leaf.ndim, reverse=reverse)


def window_min_1d(a, length: int, axis: int):
    """out[j] = min(a[j : j + length]) along axis, for j = 0 .. n - length. O(n)."""
    return window_extreme_1d(a, length, axis, "min")


def window_extreme_1d(a, length: int, axis: int, kind: str, index=None):
    """Windowed min or max along ``axis`` with windows [j, j + length - 1].

    Args:
        a: array; ``index`` an optional integer array of the same shape carried along
            (the provenance of each value), returned for the extreme.
        length: window length >= 1 (<= a.shape[axis]).
        kind: "min" or "max".

    Returns:
        out (and the carried index) with a.shape[axis] - length + 1 entries along axis.
    """
    n = a.shape[axis]
    if not 1 <= length <= n:
        raise ValueError(f"window length {length} must be in [1, {n}]")
    if length == 1:
        return a if index is None else (a, index)
    better = jnp.less if kind == "min" else jnp.greater
    fill = jnp.inf if kind == "min" else -jnp.inf
    blocks = -(-n // length)
    pad = blocks * length - n
    a = jnp.moveaxis(a, axis, -1)
    widths = [(0, 0)] * (a.ndim - 1) + [(0, pad)]
    ap = jnp.pad(a, widths, constant_values=fill).reshape(a.shape[:-1] + (blocks, length))
    if index is None:
        op = jnp.minimum if kind == "min" else jnp.maximum
        cum = jax.lax.cummin if kind == "min" else jax.lax.cummax
        pre = cum(ap, axis=ap.ndim - 1).reshape(a.shape[:-1] + (-1,))
        suf = cum(ap, axis=ap.ndim - 1, reverse=True).reshape(a.shape[:-1] + (-1,))
        m = n - length + 1
        out = op(suf[..., :m], pre[..., length - 1:length - 1 + m])
        return jnp.moveaxis(out, -1, axis)
    idx = jnp.moveaxis(index, axis, -1)
    ip = jnp.pad(idx, widths, constant_values=-1).reshape(ap.shape)

    def op2(x, y):
        (va, ia), (vb, ib) = x, y
        take_b = better(vb, va)
        return jnp.where(take_b, vb, va), jnp.where(take_b, ib, ia)

    pv, pi = _cum((ap, ip), -1, False, op2)
    sv, si = _cum((ap, ip), -1, True, op2)
    pv, pi = pv.reshape(a.shape[:-1] + (-1,)), pi.reshape(a.shape[:-1] + (-1,))
    sv, si = sv.reshape(a.shape[:-1] + (-1,)), si.reshape(a.shape[:-1] + (-1,))
    m = n - length + 1
    v, i = op2((sv[..., :m], si[..., :m]), (pv[..., length - 1:length - 1 + m], pi[..., length - 1:length - 1 + m]))
    return jnp.moveaxis(v, -1, axis), jnp.moveaxis(i, -1, axis)


class TableDomainError(ValueError):
    """An error box around a query node leaves a non-periodic table axis."""


def table_domain_error(axis: int, x: float, half: float, table_lo: float, table_hi: float) -> TableDomainError:
    """The refusal of an error box [x - half, x + half] leaving the table's domain on ``axis``."""
    return TableDomainError(
        f"axis {axis}: the error box around x = {x:.6g} (half-width {half:.6g}) leaves the table's domain "
        f"[{table_lo:.6g}, {table_hi:.6g}]; tabulate the controller on a larger grid (a margin of at least the "
        "largest error) or verify on a smaller one")


def axis_windows(query_axis: np.ndarray, table_lo: float, table_dx: float, n_table: int, ebar: float,
                 periodic: bool, axis: int):
    """Per query node, the first table node of its window and the common window length.

    The box [x - ebar, x + ebar] touches the table cells whose nodes run from
    floor((x - ebar - lo) / dx) to ceil((x + ebar - lo) / dx). Windows all get the
    largest length (sound: a longer window only adds nodes). On a non-periodic axis a
    window that leaves the table raises; on a periodic axis indices wrap.

    Returns:
        start (len(query_axis),) int, length int (>= 1).
    """
    x = np.asarray(query_axis, float)
    r_lo = (x - ebar - table_lo) / table_dx
    r_hi = (x + ebar - table_lo) / table_dx
    # Box edges within 1e-6 of a cell of a node are taken to lie on it (float32 error
    # bounds carry that much round-off); everything else rounds outward.
    j_lo = np.floor(r_lo + 1e-6).astype(np.int64)
    j_hi = np.ceil(r_hi - 1e-6).astype(np.int64)
    j_hi = np.maximum(j_hi, j_lo)
    length = int((j_hi - j_lo).max()) + 1
    if not periodic:
        # a window given the common length from near the last node would run past it: start
        # it earlier (it still holds the touched nodes, which end at or before n_table - 1)
        j_lo = np.minimum(j_lo, max(n_table - length, 0))
        if j_lo.min() < 0 or j_hi.max() > n_table - 1:
            bad = x[(j_lo < 0) | (j_hi > n_table - 1)][0]
            raise table_domain_error(axis, bad, ebar, table_lo, table_lo + (n_table - 1) * table_dx)
    return j_lo, length


def windowed_bounds(lo_table, hi_table, starts, lengths, periodic, u_lo, u_hi):
    """min of ``lo_table`` and max of ``hi_table`` (*T, m) over per-axis windows, clamped to
    [u_lo, u_hi] (m,): arrays (*query shape, m).

    starts[k]: (n_query_k,) first table index of each window on axis k (numpy ints);
    lengths[k]: the window length on axis k; periodic[k]: whether axis k wraps.
    """
    spans = tuple(int(st.max() - st.min() + L) for st, L in zip(starts, lengths))
    lo, hi = _extremes(lo_table, hi_table, tuple(jnp.asarray(s, jnp.int32) for s in starts),
                       tuple(int(s.min()) for s in starts), tuple(lengths), spans, tuple(periodic))
    return jnp.clip(lo, u_lo, u_hi), jnp.clip(hi, u_lo, u_hi)


@functools.partial(jax.jit, static_argnames=("first", "lengths", "spans", "periodic"))
def _extremes(lo_table, hi_table, starts, first, lengths, spans, periodic):
    """min of ``lo_table`` and max of ``hi_table`` (*T, m) over per-axis windows, one
    separable pass per axis.

    starts[k]: (n_query_k,) first table index of each window on axis k (the smallest is
    ``first[k]``); lengths[k]: the window length; spans[k]: table nodes needed on axis k.
    Periodic axes wrap by indexing modulo the table size.
    """
    T = lo_table.shape[:-1]
    out = []
    for kind, table in (("min", lo_table), ("max", hi_table)):
        v = table
        for axis in range(len(T)):
            need = first[axis] + jnp.arange(spans[axis])
            if periodic[axis]:
                need = jnp.mod(need, T[axis])
            v = window_extreme_1d(jnp.take(v, need, axis=axis), lengths[axis], axis, kind)
            v = jnp.take(v, starts[axis] - first[axis], axis=axis)
        out.append(v)
    return out[0], out[1]


@functools.partial(jax.jit, static_argnames=("blocks",))
def _block_extremes(lo_table, hi_table, blocks):
    """min of ``lo_table`` and max of ``hi_table`` (*T, m) over the blocks [j, j + blocks[k]) on
    every axis k: arrays (T_k - blocks[k] + 1, ..., m)."""
    lo, hi = lo_table, hi_table
    for k, b in enumerate(blocks):
        lo = window_extreme_1d(lo, b, k, "min")
        hi = window_extreme_1d(hi, b, k, "max")
    return lo, hi


def variable_window_extremes(lo_table, hi_table, firsts, lasts, periodic):
    """Per query, min of ``lo_table`` and max of ``hi_table`` (*T, m) over its own window: the
    table indices firsts[k][q] .. lasts[k][q] on every axis k (numpy ints (Q,) each).

    Range min/max queries: a window of L >= 1 entries is the union of two blocks of
    2^floor(log2 L) entries, one from each end, so a query's extreme is the extreme over the
    2^n corner blocks of one table of block extremes per combination of block sizes (few, and
    powers of two: the compiled programs are shared), gathered per query. No loop over queries.
    On a periodic axis (``periodic[k]``) windows may start outside [0, T_k) and wrap (length
    at most T_k); elsewhere they must lie inside the table. Returns numpy (Q, m) each.
    """
    lo_table, hi_table = jnp.asarray(lo_table), jnp.asarray(hi_table)
    shape = lo_table.shape[:-1]
    n, m = len(shape), lo_table.shape[-1]
    firsts = [np.asarray(f, np.int64) for f in firsts]
    lasts = [np.asarray(l1, np.int64) for l1 in lasts]
    for k in range(n):
        if np.any(lasts[k] < firsts[k]):
            raise ValueError(f"axis {k}: a window ends before it starts")
        if periodic[k]:
            if np.any(lasts[k] - firsts[k] + 1 > shape[k]):
                raise ValueError(f"axis {k}: a periodic window is longer than the period")
            shift = np.floor_divide(firsts[k], shape[k]) * shape[k]  # start in [0, T_k): two periods hold it
            firsts[k], lasts[k] = firsts[k] - shift, lasts[k] - shift
            lo_table = jnp.concatenate([lo_table, lo_table], axis=k)
            hi_table = jnp.concatenate([hi_table, hi_table], axis=k)
        elif firsts[k].min() < 0 or lasts[k].max() > shape[k] - 1:
            raise ValueError(f"axis {k}: a window leaves the table [0, {shape[k] - 1}]")
    Q = len(firsts[0])
    powers = np.stack([np.floor(np.log2(l1 - f + 1)).astype(np.int64) for f, l1 in zip(firsts, lasts)], -1)
    code = np.zeros(Q, np.int64)  # the block sizes' combination as one integer (radix 64)
    for k in range(n):
        code = code * 64 + powers[:, k]
    order = np.argsort(code, kind="stable")
    groups = np.split(order, np.flatnonzero(np.diff(code[order])) + 1)
    corners = list(itertools.product((0, 1), repeat=n))
    lo = np.empty((Q, m), np.float32)
    hi = np.empty((Q, m), np.float32)
    for q in groups:
        blocks = tuple(int(2 ** v) for v in powers[q[0]])
        blo, bhi = (np.asarray(a) for a in _block_extremes(lo_table, hi_table, blocks))
        flo, fhi = blo.reshape(-1, m), bhi.reshape(-1, m)
        ends = [(firsts[k][q], lasts[k][q] - blocks[k] + 1) for k in range(n)]
        vlo = np.full((len(q), m), np.inf, np.float32)
        vhi = np.full((len(q), m), -np.inf, np.float32)
        for pick in corners:
            idx = np.ravel_multi_index(tuple(ends[k][p] for k, p in enumerate(pick)), blo.shape[:-1])
            vlo = np.minimum(vlo, flo[idx])
            vhi = np.maximum(vhi, fhi[idx])
        lo[q], hi[q] = vlo, vhi
    return lo, hi
