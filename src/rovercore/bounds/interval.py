"""Natural interval inclusion of a JAX function: sound bounds of f over a box.

``interval_bounds(fn, lo, hi)`` traces ``fn`` for one input vector and evaluates
its jaxpr with interval arithmetic, each primitive by a rule that encloses its exact
range (sin/cos by their extrema inside the interval, tan/atan monotone between
asymptotes, products by the four corner products, ...). The result contains
{fn(x) : lo <= x <= hi}; it is usually not tight (the dependency problem), which is
why results built on it are labelled conservative.

Hand-written because the options on PyPI either pin old JAX releases (immrax) or
bound only neural networks; this covers the analytic control laws users write.
The interpreter is itself JAX code, so it jits and vmaps over batches of boxes.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

__all__ = ["interval_bounds", "UnsupportedPrimitive"]


class UnsupportedPrimitive(ValueError):
    pass


def _mul(a, b):
    (al, ah), (bl, bh) = a, b
    c = jnp.stack([al * bl, al * bh, ah * bl, ah * bh])
    return c.min(0), c.max(0)


def _periodic_extrema(lo, hi, peak_at, fn):
    """Range of a 2 pi periodic function with max 1 at peak_at and min -1 at peak_at + pi."""
    two_pi = 2 * math.pi
    vals = jnp.stack([fn(lo), fn(hi)])
    out_lo, out_hi = vals.min(0), vals.max(0)
    k_max = jnp.ceil((lo - peak_at) / two_pi)
    has_max = peak_at + k_max * two_pi <= hi
    k_min = jnp.ceil((lo - peak_at - math.pi) / two_pi)
    has_min = peak_at + math.pi + k_min * two_pi <= hi
    return jnp.where(has_min, -1.0, out_lo), jnp.where(has_max, 1.0, out_hi)


def _monotone(f):
    return lambda a: (f(a[0]), f(a[1]))


def _tan(a):
    lo, hi = a
    k = jnp.floor((lo + math.pi / 2) / math.pi)  # branch of lo
    same_branch = hi < (k + 1) * math.pi - math.pi / 2
    return jnp.where(same_branch, jnp.tan(lo), -jnp.inf), jnp.where(same_branch, jnp.tan(hi), jnp.inf)


def _square(a):
    lo, hi = a
    m = jnp.maximum(lo * lo, hi * hi)
    straddles = (lo <= 0) & (hi >= 0)
    return jnp.where(straddles, 0.0, jnp.minimum(lo * lo, hi * hi)), m


def _integer_pow(a, y):
    if y == 2:
        return _square(a)
    if y == 1:
        return a
    if y % 2 == 1 and y > 0:
        return a[0] ** y, a[1] ** y
    if y % 2 == 0 and y > 0:
        lo, hi = _square(a)
        return lo ** (y // 2), hi ** (y // 2)
    raise UnsupportedPrimitive(f"integer_pow with exponent {y} has no interval rule yet")


def _div(a, b):
    bl, bh = b
    ok = (bl > 0) | (bh < 0)
    inv = (jnp.where(ok, 1.0 / bh, -jnp.inf), jnp.where(ok, 1.0 / bl, jnp.inf))
    lo, hi = _mul(a, inv)
    return jnp.where(ok, lo, -jnp.inf), jnp.where(ok, hi, jnp.inf)


def _abs(a):
    lo, hi = a
    straddles = (lo <= 0) & (hi >= 0)
    return jnp.where(straddles, 0.0, jnp.minimum(jnp.abs(lo), jnp.abs(hi))), jnp.maximum(jnp.abs(lo), jnp.abs(hi))


def _dot_general(a, b, dimension_numbers, **kw):
    # (lo, hi) x (lo, hi): centre-radius form, sound and exact for point matrices
    (al, ah), (bl, bh) = a, b
    dot = lambda x, y: jax.lax.dot_general(x, y, dimension_numbers)
    ac, ar = (al + ah) / 2, (ah - al) / 2
    bc, br = (bl + bh) / 2, (bh - bl) / 2
    c = dot(ac, bc)
    r = dot(jnp.abs(ac), br) + dot(ar, jnp.abs(bc)) + dot(ar, br)
    return c - r, c + r


_STRUCTURAL = {"broadcast_in_dim", "reshape", "squeeze", "expand_dims", "slice", "concatenate",
               "convert_element_type", "copy", "transpose", "dynamic_slice", "rev", "gather",
               "stop_gradient", "copy_p", "reduce_precision"}


def _eval(jaxpr, consts, args):
    env = {}

    def read(v):
        if hasattr(v, "val"):  # a literal
            c = jnp.asarray(v.val)
            return (c, c)
        return env[v]

    for v, c in zip(jaxpr.constvars, consts):
        env[v] = (jnp.asarray(c), jnp.asarray(c))
    for v, a in zip(jaxpr.invars, args):
        env[v] = a
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        ins = [read(v) for v in eqn.invars]
        p = eqn.params
        if name in ("pjit", "jit", "closed_call", "core_call", "remat", "checkpoint", "custom_jvp_call",
                    "custom_vjp_call", "custom_vjp_call_jaxpr"):
            sub = p.get("jaxpr") or p.get("call_jaxpr") or p.get("fun_jaxpr")
            closed = sub if hasattr(sub, "jaxpr") else None
            inner = closed.jaxpr if closed is not None else sub
            inner_consts = closed.consts if closed is not None else []
            outs = _eval(inner, inner_consts, ins)
        elif name == "select_n":
            (pl, ph), cases = ins[0], ins[1:]
            known = pl == ph  # the predicate is decided over the whole box
            c_lo = functools.reduce(jnp.minimum, [c[0] for c in cases])
            c_hi = functools.reduce(jnp.maximum, [c[1] for c in cases])
            sel_lo = jax.lax.select_n(pl, *[c[0] for c in cases])
            sel_hi = jax.lax.select_n(pl, *[c[1] for c in cases])
            outs = [(jnp.where(known, sel_lo, c_lo), jnp.where(known, sel_hi, c_hi))]
        elif name in ("lt", "le", "gt", "ge"):
            (al, ah), (bl, bh) = ins
            if name in ("gt", "ge"):
                (al, ah), (bl, bh) = (bl, bh), (al, ah)
            strict = name in ("lt", "gt")
            surely = (ah < bl) if strict else (ah <= bl)
            possibly = (al < bh) if strict else (al <= bh)
            outs = [(surely, possibly)]  # False <= True: (lo, hi) of a boolean
        elif name in _STRUCTURAL:
            outs = [tuple(eqn.primitive.bind(*[x[k] for x in ins], **p) for k in (0, 1))]
        elif name == "add":
            (al, ah), (bl, bh) = ins
            outs = [(al + bl, ah + bh)]
        elif name == "sub":
            (al, ah), (bl, bh) = ins
            outs = [(al - bh, ah - bl)]
        elif name == "neg":
            outs = [(-ins[0][1], -ins[0][0])]
        elif name == "mul":
            outs = [_mul(*ins)]
        elif name == "div":
            outs = [_div(*ins)]
        elif name == "max":
            (al, ah), (bl, bh) = ins
            outs = [(jnp.maximum(al, bl), jnp.maximum(ah, bh))]
        elif name == "min":
            (al, ah), (bl, bh) = ins
            outs = [(jnp.minimum(al, bl), jnp.minimum(ah, bh))]
        elif name == "clamp":
            (ml, mh), (xl, xh), (Ml, Mh) = ins
            outs = [(jnp.clip(xl, ml, Ml), jnp.clip(xh, mh, Mh))]
        elif name in ("exp", "log", "tanh", "logistic", "atan", "sqrt", "log1p", "expm1", "asinh", "erf",
                      "cbrt", "asin"):
            outs = [_monotone(getattr(jax.lax, name))(ins[0])]
        elif name == "tan":
            outs = [_tan(ins[0])]
        elif name == "sin":
            outs = [_periodic_extrema(*ins[0], math.pi / 2, jnp.sin)]
        elif name == "cos":
            outs = [_periodic_extrema(*ins[0], 0.0, jnp.cos)]
        elif name == "abs":
            outs = [_abs(ins[0])]
        elif name == "integer_pow":
            outs = [_integer_pow(ins[0], p["y"])]
        elif name == "square":
            outs = [_square(ins[0])]
        elif name == "dot_general":
            outs = [_dot_general(*ins, dimension_numbers=p["dimension_numbers"])]
        elif name in ("reduce_sum",):
            outs = [tuple(eqn.primitive.bind(x, **p) for x in ins[0])]
        elif name in ("reduce_max", "reduce_min", "argmax"):
            if name == "argmax":
                raise UnsupportedPrimitive("argmax has no interval rule")
            outs = [tuple(eqn.primitive.bind(x, **p) for x in ins[0])]
        elif name == "sign":
            outs = [(jnp.sign(ins[0][0]), jnp.sign(ins[0][1]))]
        else:
            raise UnsupportedPrimitive(
                f"primitive '{name}' has no interval rule; declare the law monotone (if it is) or "
                "tabulate it and use a TabulatedController")
        if not eqn.primitive.multiple_results:
            outs = outs[:1]
        for v, o in zip(eqn.outvars, outs):
            env[v] = o
    return [read(v) for v in jaxpr.outvars]


def interval_bounds(fn, lo, hi):
    """Sound (lo, hi) of fn over the box [lo, hi] (one box, (n,)); jit/vmap-able."""
    lo = jnp.asarray(lo)
    hi = jnp.asarray(hi)
    closed = jax.make_jaxpr(fn)(lo)
    (out,) = _eval(closed.jaxpr, closed.consts, [(lo, hi)])
    # outward rounding: the rules evaluate endpoints in floating point
    olo, ohi = out
    pad = lambda v: 4 * jnp.finfo(jnp.result_type(v, jnp.float32)).eps * (1 + jnp.abs(v))
    return olo - pad(olo), ohi + pad(ohi)
