"""Sound output bounds of MLP controllers over boxes of inputs: IBP and CROWN.

``ibp(controller, lo, hi)`` and ``crown(controller, lo, hi)`` take batches of boxes
(..., n) of *raw* controller inputs and return (lower, upper) of shape (..., m) that
contain every output of the whole pipeline (input clip, sin/cos embedding,
normalisation, the network, output scaling, actuator clamp):

* the clip, embedding and normalisation are bounded by interval arithmetic (the sin
  and cos ranges are exact on each interval);
* the network by interval bound propagation (IBP) or by CROWN: a backward linear
  relaxation (ReLU: the triangle upper bound and the adaptive lower slope; leaky
  ReLU likewise; tanh and sigmoid: chord and tangent on the convex or concave side,
  constant bounds across the inflection point), with every intermediate bound
  intersected with IBP's, so CROWN is never looser than IBP;
* CROWN-IBP (Zhang et al. 2020, what the paper's reference code ran): IBP for every
  intermediate bound, one CROWN backward pass for the output only; kept as the peer;
* outputs are widened outward by a float32 round-off margin (or float64 on request).

Hand-written because auto_LiRPA cannot be installed here (its PyPI release needs
torch < 1.13) and no JAX package bounds this whole pipeline; the code is batched,
jitted JAX, the same on CPU and GPU.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np

from ..interval import periodic_extrema

__all__ = ["ibp", "crown", "crown_ibp", "feature_box"]


def feature_box(ctrl, lo, hi):
    """Box of the network's normalised input features for raw boxes (..., n)."""
    lo = jnp.clip(lo, ctrl.in_min, ctrl.in_max)
    hi = jnp.clip(hi, ctrl.in_min, ctrl.in_max)
    if ctrl.periodic_inputs:
        flo, fhi = [], []
        for i in range(ctrl.n_inputs):
            l, h = lo[..., i:i + 1], hi[..., i:i + 1]
            if i in ctrl.periodic_inputs:
                s = periodic_extrema(l, h, math.pi / 2, jnp.sin)
                c = periodic_extrema(l, h, 0.0, jnp.cos)
                flo += [s[0], c[0]]
                fhi += [s[1], c[1]]
            else:
                flo.append(l)
                fhi.append(h)
        lo, hi = jnp.concatenate(flo, -1), jnp.concatenate(fhi, -1)
    return (lo - ctrl.in_mean) / ctrl.in_std, (hi - ctrl.in_mean) / ctrl.in_std


def _act_interval(name, l, u, slope):
    if name == "relu":
        return jnp.maximum(l, 0), jnp.maximum(u, 0)
    if name == "leaky_relu":
        f = lambda z: jnp.where(z >= 0, z, slope * z)
        return f(l), f(u)
    if name == "tanh":
        return jnp.tanh(l), jnp.tanh(u)
    if name == "sigmoid":
        return jax.nn.sigmoid(l), jax.nn.sigmoid(u)
    return l, u


def _affine_interval(W, b, l, u):
    c, r = (l + u) / 2, (u - l) / 2
    return c @ W.T + b - r @ jnp.abs(W).T, c @ W.T + b + r @ jnp.abs(W).T


def _output(ctrl, yl, yu):
    s, o = ctrl.out_scale, ctrl.out_offset
    lo = jnp.where(s >= 0, s * yl, s * yu) + o
    hi = jnp.where(s >= 0, s * yu, s * yl) + o
    return jnp.clip(lo, ctrl.u_lo, ctrl.u_hi), jnp.clip(hi, ctrl.u_lo, ctrl.u_hi)


def _widen(lo, hi):
    eps = 8 * jnp.finfo(lo.dtype).eps
    return lo - eps * (1 + jnp.abs(lo)), hi + eps * (1 + jnp.abs(hi))


def _ibp_layers(ctrl, zl, zu):
    pre = []
    l, u = zl, zu
    for (W, b), a in zip(ctrl.weights, ctrl.activations):
        l, u = _affine_interval(W, b, l, u)
        pre.append((l, u))
        l, u = _act_interval(a, l, u, ctrl.leaky_slope)
    return pre, (l, u)


@jax.jit
def _ibp(ctrl, lo, hi):
    zl, zu = feature_box(ctrl, lo, hi)
    _, (yl, yu) = _ibp_layers(ctrl, zl, zu)
    return _widen(*_output(ctrl, yl, yu))


def ibp(controller, lo, hi):
    """Interval bound propagation: (lower, upper) (..., m) for boxes (..., n)."""
    lo, hi = _boxes(controller, lo, hi)
    return _ibp(controller, lo, hi)


def _relax(name, l, u, slope):
    """Linear bounds al z + bl <= act(z) <= au z + bu on [l, u] (per neuron, batched)."""
    one, zero = jnp.ones_like(l), jnp.zeros_like(l)
    if name == "identity":
        return one, zero, one, zero
    if name in ("relu", "leaky_relu"):
        s = 0.0 if name == "relu" else slope
        cross = (l < 0) & (u > 0)
        width = jnp.where(cross, u - l, 1.0)
        au_c = (u - s * l) / width
        bu_c = u - au_c * u
        al_c = jnp.where(u > -l, 1.0, s)
        al = jnp.where(l >= 0, 1.0, jnp.where(u <= 0, s, al_c))
        au = jnp.where(l >= 0, 1.0, jnp.where(u <= 0, s, au_c))
        bu = jnp.where(cross, bu_c, 0.0)
        return al, zero, au, bu
    f = jnp.tanh if name == "tanh" else jax.nn.sigmoid
    df = (lambda z: 1 - jnp.tanh(z) ** 2) if name == "tanh" else (lambda z: jax.nn.sigmoid(z) * (1 - jax.nn.sigmoid(z)))
    fl, fu = f(l), f(u)
    wide = u - l > 1e-6
    chord = jnp.where(wide, (fu - fl) / jnp.where(wide, u - l, 1.0), df(l))
    chord_b = fl - chord * l
    m = (l + u) / 2
    tan_a = df(m)
    tan_b = f(m) - tan_a * m
    concave = l >= 0  # tanh and sigmoid are concave for z >= 0, convex for z <= 0
    convex = u <= 0
    al = jnp.where(concave, chord, jnp.where(convex, tan_a, 0.0))
    bl = jnp.where(concave, chord_b, jnp.where(convex, tan_b, fl))
    au = jnp.where(concave, tan_a, jnp.where(convex, chord, 0.0))
    bu = jnp.where(concave, tan_b, jnp.where(convex, chord_b, fu))
    return al, bl, au, bu


def _backward(ctrl, k, relax, zl, zu):
    """CROWN bounds of layer k's pre-activation over the feature box (batched).

    The first backward step has one coefficient matrix for all boxes; it is split
    into a centre and a radius part, lam (al + au)/2 and |lam| (au - al)/2, so both
    bounds cost two matrix products instead of four.
    """
    W, b = ctrl.weights[k]
    batch = zl.shape[:-1]
    if k == 0:
        lam_l = lam_u = W
        bias_l = bias_u = b + jnp.zeros(batch + b.shape, zl.dtype)
    else:
        al, bl, au, bu = relax[k - 1]
        Wj, bj = ctrl.weights[k - 1]
        mid_a, rad_a = (al + au) / 2, (au - al) / 2
        mid_b, rad_b = (bl + bu) / 2, (bu - bl) / 2
        absW = jnp.abs(W)
        if W.shape[0] > Wj.shape[1]:  # many rows: one (B v, w) x (w, r) product per part, then (B, r, v)
            B_, w_, v_ = mid_a.shape[0], Wj.shape[0], Wj.shape[1]
            cols = Wj.T[None]  # (1, v, w): column c of Wj scaled per box is a row of the big product
            S = jnp.swapaxes(((mid_a[:, None, :] * cols).reshape(B_ * v_, w_) @ W.T).reshape(B_, v_, -1), 1, 2)
            D = jnp.swapaxes(((rad_a[:, None, :] * cols).reshape(B_ * v_, w_) @ absW.T).reshape(B_, v_, -1), 1, 2)
        else:  # few rows: scale the rows per box, then a batched product
            S = (W[None] * mid_a[:, None, :]) @ Wj
            D = (absW[None] * rad_a[:, None, :]) @ Wj
        lam_l, lam_u = S - D, S + D
        s_b = (mid_b + mid_a * bj) @ W.T
        d_b = (rad_b + rad_a * bj) @ absW.T
        bias_l, bias_u = b + s_b - d_b, b + s_b + d_b
        for j in range(k - 2, -1, -1):
            al, bl, au, bu = relax[j]
            Wj, bj = ctrl.weights[j]
            lp, ln = jnp.maximum(lam_l, 0), jnp.minimum(lam_l, 0)
            eff = lp * al[:, None, :] + ln * au[:, None, :]
            bias_l = bias_l + jnp.einsum("brw,bw->br", lp, bl) + jnp.einsum("brw,bw->br", ln, bu) + eff @ bj
            lam_l = eff @ Wj
            up, un = jnp.maximum(lam_u, 0), jnp.minimum(lam_u, 0)
            eff = up * au[:, None, :] + un * al[:, None, :]
            bias_u = bias_u + jnp.einsum("brw,bw->br", up, bu) + jnp.einsum("brw,bw->br", un, bl) + eff @ bj
            lam_u = eff @ Wj
    c, r = (zl + zu) / 2, (zu - zl) / 2

    def conc(lam, sign):
        if lam.ndim == 2:
            return c @ lam.T + sign * (r @ jnp.abs(lam).T)
        # elementwise products and a short reduction fuse better than a batched matvec
        return jnp.sum(lam * c[:, None, :] + sign * jnp.abs(lam) * r[:, None, :], axis=-1)

    return conc(lam_l, -1.0) + bias_l, conc(lam_u, 1.0) + bias_u


@jax.jit
def _crown(ctrl, lo, hi):
    zl, zu = feature_box(ctrl, lo, hi)
    ibp_pre, _ = _ibp_layers(ctrl, zl, zu)
    relax = []
    pre = None
    L = len(ctrl.weights)
    for k in range(L):
        if k == 0:
            l, u = ibp_pre[0]  # exact for the first affine layer
        else:
            l, u = _backward(ctrl, k, relax, zl, zu)
            # intersect with IBP on the same (already tightened) earlier bounds
            pl, pu = pre
            al_, au_ = _act_interval(ctrl.activations[k - 1], pl, pu, ctrl.leaky_slope)
            il, iu = _affine_interval(*ctrl.weights[k], al_, au_)
            l, u = jnp.maximum(l, il), jnp.minimum(u, iu)
        pre = (l, u)
        relax.append(_relax(ctrl.activations[k], l, u, ctrl.leaky_slope))
    yl, yu = _act_interval(ctrl.activations[-1], *pre, ctrl.leaky_slope)
    return _widen(*_output(ctrl, yl, yu))


@jax.jit
def _crown_ibp(ctrl, lo, hi):
    zl, zu = feature_box(ctrl, lo, hi)
    ibp_pre, _ = _ibp_layers(ctrl, zl, zu)
    L = len(ctrl.weights)
    relax = [_relax(ctrl.activations[k], *ibp_pre[k], ctrl.leaky_slope) for k in range(L - 1)]
    if L == 1:
        l, u = ibp_pre[0]
    else:
        l, u = _backward(ctrl, L - 1, relax, zl, zu)
        l, u = jnp.maximum(l, ibp_pre[-1][0]), jnp.minimum(u, ibp_pre[-1][1])
    yl, yu = _act_interval(ctrl.activations[-1], l, u, ctrl.leaky_slope)
    return _widen(*_output(ctrl, yl, yu))


def _boxes(controller, lo, hi):
    lo = jnp.asarray(lo, jnp.float32)
    hi = jnp.asarray(hi, jnp.float32)
    if lo.shape != hi.shape or lo.shape[-1] != controller.n_inputs:
        raise ValueError(f"boxes must be (..., {controller.n_inputs}) with lo and hi of one shape, got "
                         f"{lo.shape} and {hi.shape}")
    if bool(jnp.any(lo > hi)):
        raise ValueError("box with lo > hi: swap the bounds")
    if not bool(jnp.all(jnp.isfinite(lo) & jnp.isfinite(hi))):
        raise ValueError("boxes must be finite")
    return lo, hi


def crown(controller, lo, hi, batch: int = 1024):
    """CROWN bounds (lower, upper) (..., m) for boxes (..., n), in batches."""
    return _batched(_crown, controller, lo, hi, batch)


def crown_ibp(controller, lo, hi, batch: int = 1024):
    """CROWN-IBP bounds (lower, upper) (..., m): IBP intermediates, CROWN output layer."""
    return _batched(_crown_ibp, controller, lo, hi, batch)


def _batched(fn, controller, lo, hi, batch):
    lo, hi = _boxes(controller, lo, hi)
    shape = lo.shape[:-1]
    m, n = controller.m, lo.shape[-1]
    # chunks are cut from host copies: slicing a device array costs a dispatch per chunk,
    # which cost more than the bounds themselves at these sizes
    flo, fhi = np.asarray(lo).reshape(-1, n), np.asarray(hi).reshape(-1, n)
    N = flo.shape[0]
    if N <= batch:
        a, b = fn(controller, flo, fhi)
        return a.reshape(shape + (m,)), b.reshape(shape + (m,))
    pad = -N % batch
    if pad:  # repeat the last box: padded rows are computed and dropped
        flo = np.concatenate([flo, np.repeat(flo[-1:], pad, 0)])
        fhi = np.concatenate([fhi, np.repeat(fhi[-1:], pad, 0)])
    a, b = np.empty((N + pad, m), np.float32), np.empty((N + pad, m), np.float32)

    def run(s):
        r = fn(controller, flo[s:s + batch], fhi[s:s + batch])
        a[s:s + batch], b[s:s + batch] = np.asarray(r[0]), np.asarray(r[1])

    # XLA runs one of these programs on about one core; a thread per core, each waiting for
    # its chunk, keeps them all busy (queueing every chunk asynchronously was slower)
    workers = max(1, min(4, os.cpu_count() or 1))
    with ThreadPoolExecutor(workers) as pool:
        list(pool.map(run, range(0, N + pad, batch)))
    a, b = a[:N], b[:N]
    return jnp.asarray(a.reshape(shape + (m,))), jnp.asarray(b.reshape(shape + (m,)))
