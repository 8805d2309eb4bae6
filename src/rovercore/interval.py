"""Natural interval inclusion of a JAX function: sound bounds of f over a box.

``interval_bounds(fn, lo, hi)`` traces ``fn`` for one input vector and evaluates
its jaxpr with interval arithmetic, each primitive by a rule that encloses its exact
range (sin/cos by their extrema inside the interval, tan/atan monotone between
asymptotes, products by the four corner products, a table lookup by the min/max of
the entries its index interval can reach, ...). The result contains
{fn(x) : lo <= x <= hi}; it is usually not tight (the dependency problem), which is
why results built on it are labelled conservative. It serves both the control laws
declared ``monotone=False`` and callable error bounds over a time interval.

Representation: every value of the jaxpr is a pair (lo, hi) of arrays of its dtype
with lo <= hi elementwise. A boolean is the pair (surely, possibly): False <= True.
Values computed from constants alone (literals, closed-over arrays, ``iota``) are
points and are evaluated by the primitive itself, whatever it is; so a lookup with a
constant index is exact and a ``while_loop`` over constants is allowed.

What is assumed of the function: integer arithmetic does not overflow; float -> int
conversion saturates (XLA's rule); a value outside a primitive's domain (log of a
negative number, an out-of-range lookup with NaN fill) is NaN, which no bounds
contain, so the law must stay inside the domains over the box (an end that comes out
NaN is made unbounded). Floating-point ends of library functions (exp, tanh, sin, ...),
of divisions and of sums are widened by their rounding error, since their results need
not be monotone to the last ulp; the final ends are rounded outward again. A primitive with no
sound rule here raises :class:`UnsupportedPrimitive` naming it.

Hand-written because the options on PyPI either pin old JAX releases (immrax) or
bound only neural networks; this covers the analytic laws users write.
The interpreter is itself JAX code, so it jits and vmaps over batches of boxes.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["interval_bounds", "UnsupportedPrimitive", "periodic_extrema"]

# the most index candidates a lookup with an input-dependent index may reach
_MAX_CANDIDATES = 1 << 16
_UNROLL = 16

_WHAT_TO_DO = ("rewrite the function without it (the primitives with rules: arithmetic, min/max/clip, "
               "the elementary functions, comparisons, where/select, floor/ceil/round, float/int "
               "conversions, lookups in tables, sums/max/min/sort/cumsum, lax.cond), or bound it another "
               "way: a control law that is monotone can be declared monotone=True, one that is not can be "
               "tabulated (TabulatedController), or a Controller subclass can give its own range_bounds; "
               "an error bound can be given as a BoxError or GrowingBoxError")


class UnsupportedPrimitive(ValueError):
    """A primitive of the function has no sound interval rule (the message names it)."""


def _refuse(name: str, why: str = "has no interval rule") -> UnsupportedPrimitive:
    return UnsupportedPrimitive(f"primitive '{name}' {why}; {_WHAT_TO_DO}")


# ---------------------------------------------------------------- helpers

def _extreme(dtype, top: bool):
    """The largest (``top``) or smallest value of a dtype: the identity of a running min / max."""
    dtype = np.dtype(dtype)
    if dtype == np.bool_:
        return top
    if jnp.issubdtype(dtype, jnp.integer):
        return jnp.iinfo(dtype).max if top else jnp.iinfo(dtype).min
    return jnp.inf if top else -jnp.inf


def _top(dtype):
    return _extreme(dtype, True)


def _bottom(dtype):
    return _extreme(dtype, False)


def _is_float(x) -> bool:
    return jnp.issubdtype(jnp.result_type(x), jnp.floating)


def _is_bool(x) -> bool:
    return jnp.result_type(x) == jnp.bool_


def _is_int(x) -> bool:
    return jnp.issubdtype(jnp.result_type(x), jnp.integer)


def _nan_to(x, v):
    return jnp.where(jnp.isnan(x), v, x) if _is_float(x) else x


def _corners(fn, a, b):
    """Min/max of fn over the four corners (fn monotone in each argument separately)."""
    (al, ah), (bl, bh) = a, b
    c = jnp.stack(jnp.broadcast_arrays(fn(al, bl), fn(al, bh), fn(ah, bl), fn(ah, bh)))
    return c.min(0), c.max(0)


def _mul(a, b):
    (al, ah), (bl, bh) = a, b
    # 0 * inf is 0 here: an infinite end means "unbounded", the values themselves are finite
    prod = lambda x, y: _nan_to(x * y, 0) if _is_float(x * y) else x * y
    return _corners(prod, (al, ah), (bl, bh))


def periodic_extrema(lo, hi, peak_at, fn):
    """Range (lo, hi) of a 2 pi periodic function ``fn`` (sin or cos) over the intervals
    [lo, hi] (arrays of one shape, rad), given that its max 1 is at ``peak_at`` and its min -1
    at ``peak_at`` + pi: the end values, widened to +-1 where a peak lies inside."""
    two_pi = 2 * math.pi
    vals = jnp.stack([fn(lo), fn(hi)])
    out_lo, out_hi = vals.min(0), vals.max(0)
    k_max = jnp.ceil((lo - peak_at) / two_pi)
    has_max = peak_at + k_max * two_pi <= hi
    k_min = jnp.ceil((lo - peak_at - math.pi) / two_pi)
    has_min = peak_at + math.pi + k_min * two_pi <= hi
    wide = ~jnp.isfinite(hi - lo) | (hi - lo >= two_pi)
    return jnp.where(has_min | wide, -1.0, out_lo), jnp.where(has_max | wide, 1.0, out_hi)


def _tan(a):
    lo, hi = a
    k = jnp.floor((lo + math.pi / 2) / math.pi)  # branch of lo
    same_branch = hi < (k + 1) * math.pi - math.pi / 2
    return jnp.where(same_branch, jnp.tan(lo), -jnp.inf), jnp.where(same_branch, jnp.tan(hi), jnp.inf)


def _square(a):
    lo, hi = a
    m = jnp.maximum(lo * lo, hi * hi)
    straddles = (lo <= 0) & (hi >= 0)
    return jnp.where(straddles, jnp.zeros_like(lo), jnp.minimum(lo * lo, hi * hi)), m


def _abs(a):
    lo, hi = a
    straddles = (lo <= 0) & (hi >= 0)
    return (jnp.where(straddles, jnp.zeros_like(lo), jnp.minimum(jnp.abs(lo), jnp.abs(hi))),
            jnp.maximum(jnp.abs(lo), jnp.abs(hi)))


def _div_float(a, b):
    bl, bh = b
    ok = (bl > 0) | (bh < 0)
    inv = (jnp.where(ok, 1.0 / bh, -jnp.inf), jnp.where(ok, 1.0 / bl, jnp.inf))
    lo, hi = _mul(a, inv)
    return jnp.where(ok, lo, -jnp.inf), jnp.where(ok, hi, jnp.inf)


def _div(a, b):
    if _is_float(a[0]):
        return _div_float(a, b)
    # integer division truncates toward zero: x / y is monotone in each argument while y
    # keeps its sign, and truncation is monotone, so the extremes are at the corners of the
    # negative and of the positive part of y; y = 0 gives -1 (XLA)
    (bl, bh) = b
    dt = jnp.result_type(a[0])
    one = jnp.ones_like(bl)
    neg = bl <= -1
    pos = bh >= 1
    n_lo, n_hi = _corners(jax.lax.div, a, (jnp.where(neg, bl, -one), jnp.where(neg, jnp.minimum(bh, -1), -one)))
    p_lo, p_hi = _corners(jax.lax.div, a, (jnp.where(pos, jnp.maximum(bl, 1), one), jnp.where(pos, bh, one)))
    zero = (bl <= 0) & (bh >= 0)
    top, bottom = jnp.asarray(_top(dt), dt), jnp.asarray(_bottom(dt), dt)
    lo = jnp.minimum(jnp.where(neg, n_lo, top), jnp.where(pos, p_lo, top))
    hi = jnp.maximum(jnp.where(neg, n_hi, bottom), jnp.where(pos, p_hi, bottom))
    minus_one = jnp.asarray(-1, dt)
    return jnp.where(zero, jnp.minimum(lo, minus_one), lo), jnp.where(zero, jnp.maximum(hi, minus_one), hi)


def _integer_pow(a, y):
    if y == 0:
        one = jnp.ones_like(a[0])
        return one, one
    if y == 1:
        return a
    if y < 0:
        pos = _integer_pow(a, -y)
        one = jnp.ones_like(a[0])
        return _div((one, one), pos)
    if y == 2:
        return _square(a)
    if y % 2 == 1:
        return a[0] ** y, a[1] ** y
    lo, hi = _square(a)
    return lo ** (y // 2), hi ** (y // 2)


def _pow(a, b):
    (xl, _), (yl, _) = a, b
    # x ** y is monotone in each argument where x > 0 (or x >= 0 and y > 0): corners
    lo, hi = _corners(jnp.power, a, b)
    ok = (xl > 0) | ((xl >= 0) & (yl > 0))
    return jnp.where(ok, lo, -jnp.inf), jnp.where(ok, hi, jnp.inf)


def _rem(a, b):
    (xl, xh), (yl, yh) = a, b
    # |rem(x, y)| <= |y| with the sign of x
    ymax = jnp.maximum(jnp.abs(yl), jnp.abs(yh))
    zero = jnp.zeros_like(xl)
    g_lo = jnp.where(xl >= 0, zero, jnp.maximum(xl, -ymax))
    g_hi = jnp.where(xh <= 0, zero, jnp.minimum(xh, ymax))
    # an integer rem by 0 is x itself (XLA); a float one is NaN
    can_be_zero = (yl <= 0) & (yh >= 0)
    g_lo = jnp.where(can_be_zero, jnp.minimum(xl, zero), g_lo)
    g_hi = jnp.where(can_be_zero, jnp.maximum(xh, zero), g_hi)
    # a fixed divisor and an interval inside one period (same quotient, same sign): rem is
    # x - q y there, increasing in x; the period test compares differences, robust to rounding
    y = jnp.where(yl == 0, jnp.ones_like(yl), yl)
    rl, rh = jax.lax.rem(xl, y), jax.lax.rem(xh, y)
    one_period = ((yl == yh) & (yl != 0) & ((xl >= 0) | (xh <= 0))
                  & (jnp.abs((rh - rl) - (xh - xl)) < jnp.abs(y) / 2) & (rl <= rh))
    return jnp.where(one_period, rl, g_lo), jnp.where(one_period, rh, g_hi)


def _atan2(a, b):
    (yl, yh), (xl, xh) = a, b
    q = _div_float((yl, yh), (xl, xh))
    ok = xl > 0  # atan2(y, x) = atan(y / x) there
    return jnp.where(ok, jnp.arctan(q[0]), -math.pi), jnp.where(ok, jnp.arctan(q[1]), math.pi)


def _dot_general(a, b, **p):
    # (lo, hi) x (lo, hi): centre-radius form, sound and exact for point matrices
    (al, ah), (bl, bh) = a, b
    if not (_is_float(al) and _is_float(bl)):
        raise _refuse("dot_general", "has an interval rule for floating-point operands only")
    keep = {k: p[k] for k in ("dimension_numbers", "precision", "preferred_element_type") if k in p}
    dot = lambda x, y: jax.lax.dot_general_p.bind(x, y, **{**p, **keep})
    ac, ar = (al + ah) / 2, (ah - al) / 2
    bc, br = (bl + bh) / 2, (bh - bl) / 2
    c = dot(ac, bc)
    r = dot(jnp.abs(ac), br) + dot(ar, jnp.abs(bc)) + dot(ar, br)
    return c - r, c + r


def _compare(name, a, b):
    (al, ah), (bl, bh) = a, b
    if name in ("gt", "ge"):
        (al, ah), (bl, bh) = (bl, bh), (al, ah)
        name = "lt" if name == "gt" else "le"
    if name == "lt":
        return ah < bl, al < bh
    if name == "le":
        return ah <= bl, al <= bh
    overlap = (al <= bh) & (bl <= ah)
    single = (al == ah) & (bl == bh) & (al == bl)
    if name == "eq":
        return single, overlap
    return ~overlap, ~single  # ne


def _convert(x, p):
    lo, hi = x
    new = np.dtype(p["new_dtype"])
    bind = lambda v: jax.lax.convert_element_type_p.bind(v, **p)
    src = np.dtype(jnp.result_type(lo))
    if jnp.issubdtype(new, jnp.complexfloating) or jnp.issubdtype(src, jnp.complexfloating):
        raise _refuse("convert_element_type", "has no interval rule for complex numbers")
    if new == np.bool_ and src != np.bool_:
        # x != 0: surely where the interval excludes 0, possibly unless it is exactly {0}
        return (lo > 0) | (hi < 0), (lo != 0) | (hi != 0)
    if src == np.bool_ or jnp.issubdtype(new, jnp.floating) or jnp.issubdtype(src, jnp.floating):
        # monotone: False -> 0 < True -> 1, rounding to nearest, truncation toward zero that
        # saturates at the integer range
        return bind(lo), bind(hi)
    # integer -> integer wraps outside the target range: exact inside it, the whole range else
    info = jnp.iinfo(new)
    fits = (lo >= info.min) & (hi <= info.max) if jnp.iinfo(src).min < info.min or jnp.iinfo(src).max > info.max \
        else jnp.ones(jnp.shape(lo), bool)
    return (jnp.where(fits, bind(lo), jnp.asarray(info.min, new)),
            jnp.where(fits, bind(hi), jnp.asarray(info.max, new)))


def _select_n(pred, cases):
    (pl, ph) = pred
    n = len(cases)
    # the reachable cases: an index out of range is undefined, so clamp it to [0, n - 1]
    il = jnp.clip(jnp.asarray(pl, jnp.int32), 0, n - 1)
    ih = jnp.clip(jnp.asarray(ph, jnp.int32), 0, n - 1)
    shape = jnp.broadcast_shapes(jnp.shape(pl), *[jnp.shape(c[0]) for c in cases])
    dt = jnp.result_type(cases[0][0])
    lo = jnp.full(shape, _top(dt), dt)
    hi = jnp.full(shape, _bottom(dt), dt)
    for k, (cl, ch) in enumerate(cases):
        reach = (il <= k) & (k <= ih)
        lo = jnp.where(reach, jnp.minimum(lo, cl), lo)
        hi = jnp.where(reach, jnp.maximum(hi, ch), hi)
    return lo, hi


def _arg_extreme(name, x, p):
    lo, hi = x
    (axis,) = p["axes"]
    idx_dt = p["index_dtype"]
    n = lo.shape[axis]
    if name == "argmax":  # the winner k has hi_k >= x_k = max x >= max lo
        cand = hi >= jnp.max(lo, axis=axis, keepdims=True)
    else:
        cand = lo <= jnp.min(hi, axis=axis, keepdims=True)
    iota = jax.lax.broadcasted_iota(idx_dt, lo.shape, axis)
    first = jnp.min(jnp.where(cand, iota, n), axis=axis).astype(idx_dt)
    last = jnp.max(jnp.where(cand, iota, -1), axis=axis).astype(idx_dt)
    return first, last


def _candidates(counts):
    """Number of candidate index vectors and a function k -> vector (each entry in [0, count_j))."""
    total = int(np.prod(counts, dtype=np.int64)) if counts else 1
    strides = np.cumprod([1] + list(counts[:0:-1]))[::-1] if counts else np.array([], int)

    def vector(k):
        return [(k // int(s)) % int(c) for s, c in zip(strides, counts)]

    return total, vector


def _hull_over(total, name, step, init):
    if total > _MAX_CANDIDATES:
        raise _refuse(name, f"with an input-dependent index reaches {total} candidate positions, over the "
                            f"limit of {_MAX_CANDIDATES} this interpreter enumerates")
    if total <= _UNROLL:  # a few candidates: unrolled, no loop to compile
        acc = init
        for k in range(total):
            acc = step(k, acc)
        return acc
    return jax.lax.fori_loop(0, total, step, init)


def _gather(x, idx, p, index_is_point):
    olo, ohi = x
    il, ih = idx
    bind = lambda o, i: jax.lax.gather_p.bind(o, i, **p)
    if index_is_point:
        return bind(olo, il), bind(ohi, il)
    dn = p["dimension_numbers"]
    mode = getattr(p["mode"], "name", str(p["mode"]))
    if mode not in ("CLIP", "FILL_OR_DROP", "PROMISE_IN_BOUNDS"):
        raise _refuse("gather", f"in mode {mode} has no interval rule for an input-dependent index")
    sizes = p["slice_sizes"]
    dims = list(dn.start_index_map)
    bounds = [olo.shape[d] - sizes[d] for d in dims]  # the largest in-range start of each
    b = jnp.asarray(bounds, il.dtype)
    # the reachable in-range starts of each index vector: clamped (CLIP; XLA clamps a promise
    # it is not kept) or those inside the range (FILL_OR_DROP, the rest give the fill value)
    clo, chi = jnp.clip(il, 0, b), jnp.clip(ih, 0, b)
    outside = jnp.any((il < 0) | (ih > b), axis=-1)
    if mode == "FILL_OR_DROP":
        inside = jnp.all((ih >= 0) & (il <= b), axis=-1)
    else:
        inside = jnp.ones(outside.shape, bool)
        outside = jnp.zeros(outside.shape, bool)
    out_shape = jax.eval_shape(bind, olo, il).shape
    to_out = lambda m: jnp.broadcast_to(jnp.expand_dims(m, tuple(dn.offset_dims)), out_shape)
    total, vector = _candidates([c + 1 for c in bounds])
    dt = olo.dtype

    def step(k, acc):
        lo, hi = acc
        c = jnp.stack(vector(k)).astype(il.dtype)
        reach = to_out(inside & jnp.all((clo <= c) & (c <= chi), axis=-1))
        ci = jnp.broadcast_to(c, il.shape)
        return (jnp.where(reach, jnp.minimum(lo, bind(olo, ci)), lo),
                jnp.where(reach, jnp.maximum(hi, bind(ohi, ci)), hi))

    lo, hi = _hull_over(total, "gather", step, (jnp.full(out_shape, _top(dt), dt),
                                                jnp.full(out_shape, _bottom(dt), dt)))
    if mode == "FILL_OR_DROP":
        fill = p.get("fill_value")
        if fill is None or (isinstance(fill, float) and math.isnan(fill)):
            # a NaN fill is no number: the only sound statement is "unbounded"
            fl, fh = _bottom(dt), _top(dt)
        else:
            fl = fh = fill
        lo = jnp.where(to_out(outside), jnp.minimum(lo, jnp.asarray(fl, dt)), lo)
        hi = jnp.where(to_out(outside), jnp.maximum(hi, jnp.asarray(fh, dt)), hi)
    return lo, hi


def _dynamic_slice(x, starts, p, points):
    olo, ohi = x
    sizes = p["slice_sizes"]
    bind = lambda o, s: jax.lax.dynamic_slice_p.bind(o, *s, **p)
    return _enumerate_starts("dynamic_slice", olo.shape, sizes, starts, points,
                             lambda s: (bind(olo, s), bind(ohi, s)), jax.eval_shape(
                                 lambda o: bind(o, [s[0] for s in starts]), olo).shape, olo.dtype)


def _dynamic_update_slice(x, upd, starts, p, points):
    olo, ohi = x
    ulo, uhi = upd
    bind = jax.lax.dynamic_update_slice_p.bind
    return _enumerate_starts("dynamic_update_slice", olo.shape, ulo.shape, starts, points,
                             lambda s: (bind(olo, ulo, *s, **p), bind(ohi, uhi, *s, **p)), olo.shape, olo.dtype)


def _enumerate_starts(name, shape, sizes, starts, points, fn, out_shape, dt):
    """Hull of fn(starts) over the reachable starts (each clamped to [0, shape - size], as XLA does)."""
    if all(points):
        return fn([s[0] for s in starts])
    free = [j for j, pt in enumerate(points) if not pt]
    counts = [shape[j] - sizes[j] + 1 for j in free]
    total, vector = _candidates(counts)

    def step(k, acc):
        lo, hi = acc
        v = vector(k)
        s = [st[0] for st in starts]
        reach = True
        for j, c in zip(free, v):
            bound = shape[j] - sizes[j]
            c = jnp.asarray(c, jnp.result_type(starts[j][0]))
            reach = reach & (jnp.clip(starts[j][0], 0, bound) <= c) & (c <= jnp.clip(starts[j][1], 0, bound))
            s[j] = c
        vl, vh = fn(s)
        return jnp.where(reach, jnp.minimum(lo, vl), lo), jnp.where(reach, jnp.maximum(hi, vh), hi)

    return _hull_over(total, name, step, (jnp.full(out_shape, _top(dt), dt), jnp.full(out_shape, _bottom(dt), dt)))


# ---------------------------------------------------------------- the interpreter

# each output is the primitive applied to the lower ends and to the upper ends: exact for
# rearrangements, and sound for every primitive nondecreasing in each input
_STRUCTURAL = {"broadcast_in_dim", "reshape", "squeeze", "expand_dims", "slice", "concatenate", "copy",
               "copy_p", "transpose", "rev", "pad", "stack", "unstack", "split", "optimization_barrier",
               "reduce_precision", "stop_gradient",
               "add", "max", "min", "clamp", "reduce_sum", "reduce_max", "reduce_min", "cumsum", "cummax",
               "cummin", "cumlogsumexp", "exp", "exp2", "log", "tanh", "logistic", "atan", "sqrt", "cbrt",
               "log1p", "expm1", "asinh", "sinh", "atanh", "acosh", "asin", "erf", "erf_inv", "floor",
               "ceil", "round", "sign"}
_DECREASING = {"neg", "rsqrt", "acos", "erfc"}
# not correctly rounded (library approximations, a reciprocal then a product): their floating-
# point results need not be monotone to the last ulp, so the ends are widened by a few ulps
_APPROXIMATE = {"exp", "exp2", "log", "tanh", "logistic", "atan", "cbrt", "log1p", "expm1", "asinh", "sinh",
                "atanh", "acosh", "asin", "erf", "erf_inv", "cumlogsumexp", "rsqrt", "acos", "erfc", "sin",
                "cos", "tan", "cosh", "pow", "atan2", "div"}
# sums in another order than the law's: widened by the sum's rounding error bound
_SUMS = {"reduce_sum", "cumsum", "dot_general"}
_BOOL_ONLY = {"and", "or", "not", "xor", "reduce_and", "reduce_or"}
_CALLS = {"pjit", "jit", "closed_call", "core_call", "remat", "checkpoint", "custom_jvp_call",
          "custom_vjp_call", "custom_vjp_call_jaxpr", "custom_lin"}


def _sub_jaxpr(p):
    sub = p.get("jaxpr") or p.get("call_jaxpr") or p.get("fun_jaxpr")
    if hasattr(sub, "jaxpr"):
        return sub.jaxpr, sub.consts
    return sub, []


def _point_eval(eqn, vals):
    params = eqn.primitive.get_bind_params(eqn.params)
    subfuns = ()
    if isinstance(params, tuple):  # older JAX: (subfuns, params)
        subfuns, params = params
    out = eqn.primitive.bind(*subfuns, *vals, **params)
    return list(out) if eqn.primitive.multiple_results else [out]


def _ulps(v, k):
    return k * jnp.finfo(v.dtype).eps * jnp.abs(v) + k * jnp.finfo(v.dtype).tiny


def _rule(eqn, ins, points):
    """Interval outputs of one equation, widened where floating point may break monotonicity."""
    outs = _exact_rule(eqn, ins, points)
    name = eqn.primitive.name
    if not outs or not _is_float(outs[0][0]):
        return outs
    # a NaN end (inf - inf, 0 * inf, a domain error) means nothing is known: unbounded, so no
    # NaN reaches a comparison or a float -> int conversion (where NaN would become 0)
    outs = [(_nan_to(lo, -jnp.inf), _nan_to(hi, jnp.inf)) for lo, hi in outs]
    if name in _APPROXIMATE:
        return [(lo - _ulps(lo, 4), hi + _ulps(hi, 4)) for lo, hi in outs]
    if name in _SUMS:
        # |fl(sum) - sum| <= n eps sum |terms|: bound the terms' magnitudes with the same sum
        mag = [jnp.maximum(jnp.abs(x[0]), jnp.abs(x[1])) for x in ins]
        if name == "dot_general":
            (lhs_contract, _), _ = eqn.params["dimension_numbers"]
            n = int(np.prod([ins[0][0].shape[d] for d in lhs_contract], dtype=np.int64)) + 2
            size = jax.lax.dot_general(mag[0], mag[1], eqn.params["dimension_numbers"])
        else:
            shape = ins[0][0].shape
            n = (int(np.prod([shape[d] for d in eqn.params["axes"]], dtype=np.int64)) if name == "reduce_sum"
                 else shape[eqn.params["axis"]]) + 1
            size = eqn.primitive.bind(mag[0], **eqn.params)
        pad = n * jnp.finfo(outs[0][0].dtype).eps * size + jnp.finfo(outs[0][0].dtype).tiny
        return [(lo - pad, hi + pad) for lo, hi in outs]
    return outs


def _exact_rule(eqn, ins, points):
    name = eqn.primitive.name
    p = eqn.params
    lows = [x[0] for x in ins]
    highs = [x[1] for x in ins]
    bind = lambda *a: eqn.primitive.bind(*a, **p)
    if name in _BOOL_ONLY and not all(_is_bool(x) for x in lows):
        raise _refuse(name, "on integers is bitwise and has no interval rule (on booleans it has)")
    if name == "sort" and len(ins) != 1:
        raise _refuse(name, "with several operands (sorting values by keys) has no interval rule; one "
                            "operand has")
    if name in _STRUCTURAL or name in ("and", "or", "reduce_and", "reduce_or", "sort"):
        r_lo, r_hi = bind(*lows), bind(*highs)
        if eqn.primitive.multiple_results:
            return list(zip(r_lo, r_hi))
        return [(r_lo, r_hi)]
    if name in _DECREASING or name == "not":
        (lo, hi), = ins
        return [(bind(hi), bind(lo))]
    if name == "xor":
        (al, ah), (bl, bh) = ins
        a_known, b_known = al == ah, bl == bh
        return [(a_known & b_known & (al != bl), ~(a_known & b_known & (al == bl)))]
    if name == "select_n":
        return [_select_n(ins[0], ins[1:])]
    if name in ("lt", "le", "gt", "ge", "eq", "ne"):
        return [_compare(name, *ins)]
    if name == "convert_element_type":
        return [_convert(ins[0], p)]
    if name == "sub":
        (al, ah), (bl, bh) = ins
        return [(al - bh, ah - bl)]
    if name == "mul":
        if _is_bool(lows[0]):
            raise _refuse(name, "on booleans has no interval rule")
        a, b = eqn.invars
        if a is b and not hasattr(a, "val"):
            # x * x of one variable is a square (>= 0): the corner products of two independent
            # copies would give [-1, 1] for x in [-1, 1], and a divisor 1 + x * x would contain 0
            return [_square(ins[0])]
        return [_mul(*ins)]
    if name == "div":
        return [_div(*ins)]
    if name == "rem":
        return [_rem(*ins)]
    if name == "pow":
        return [_pow(*ins)]
    if name == "atan2":
        return [_atan2(*ins)]
    if name == "tan":
        return [_tan(ins[0])]
    if name == "sin":
        return [periodic_extrema(*ins[0], math.pi / 2, jnp.sin)]
    if name == "cos":
        return [periodic_extrema(*ins[0], 0.0, jnp.cos)]
    if name == "cosh":
        lo, hi = _abs(ins[0])
        return [(jnp.cosh(lo), jnp.cosh(hi))]
    if name == "abs":
        return [_abs(ins[0])]
    if name == "integer_pow":
        return [_integer_pow(ins[0], p["y"])]
    if name == "square":
        return [_square(ins[0])]
    if name == "dot_general":
        return [_dot_general(*ins, **p)]
    if name == "reduce_prod":
        lo, hi = ins[0]
        axes = tuple(p["axes"])
        move = lambda v: jnp.moveaxis(v, axes, tuple(range(len(axes)))).reshape((-1,) + tuple(
            d for j, d in enumerate(v.shape) if j not in axes))
        lo, hi = move(lo), move(hi)
        acc = (jnp.ones_like(lo[0]), jnp.ones_like(hi[0]))
        for k in range(lo.shape[0]):  # one interval product per factor
            acc = _mul(acc, (lo[k], hi[k]))
        return [acc]
    if name in ("argmax", "argmin"):
        return [_arg_extreme(name, ins[0], p)]
    if name == "gather":
        return [_gather(ins[0], ins[1], p, points[1])]
    if name == "dynamic_slice":
        return [_dynamic_slice(ins[0], ins[1:], p, points[1:])]
    if name == "dynamic_update_slice":
        return [_dynamic_update_slice(ins[0], ins[1], ins[2:], p, points[2:])]
    if name in ("scatter", "scatter-add", "scatter_add", "scatter-min", "scatter_min", "scatter-max",
                "scatter_max"):
        if not points[1]:
            raise _refuse(name, "with an input-dependent index has no interval rule")
        # with fixed indices the result is nondecreasing in the operand and the updates
        return [(bind(lows[0], lows[1], lows[2]), bind(highs[0], lows[1], highs[2]))]
    if name in ("while", "scan"):
        raise _refuse(name, "(a loop whose inputs depend on the box) has no interval rule; unroll it into "
                            "a Python loop")
    raise _refuse(name)


def _eval(jaxpr, consts, args, arg_points):
    env, point = {}, set()

    def read(v):
        if hasattr(v, "val"):  # a literal
            c = jnp.asarray(v.val)
            return (c, c), True
        return env[v], v in point

    for v, c in zip(jaxpr.constvars, consts):
        c = jnp.asarray(c)
        env[v] = (c, c)
        point.add(v)
    for v, a, pt in zip(jaxpr.invars, args, arg_points):
        env[v] = a
        if pt:
            point.add(v)
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        ins, points = zip(*[read(v) for v in eqn.invars]) if eqn.invars else ((), ())
        if all(points):
            outs = [(o, o) for o in _point_eval(eqn, [x[0] for x in ins])]
            out_points = [True] * len(outs)
        elif name in _CALLS:
            inner, inner_consts = _sub_jaxpr(eqn.params)
            outs, out_points = _eval(inner, inner_consts, list(ins), list(points))
        elif name == "cond":
            outs, out_points = _cond(eqn, ins, points)
        else:
            outs = _rule(eqn, ins, points)
            out_points = [False] * len(outs)
        for v, o, pt in zip(eqn.outvars, outs, out_points):
            env[v] = o
            if pt:
                point.add(v)
    res = [read(v) for v in jaxpr.outvars]
    return [r[0] for r in res], [r[1] for r in res]


def _cond(eqn, ins, points):
    """lax.cond / switch: the branch of a decided index, the hull of the reachable branches else."""
    branches = eqn.params["branches"]
    (il, ih), ops = ins[0], ins[1:]
    n = len(branches)
    il, ih = jnp.clip(il, 0, n - 1), jnp.clip(ih, 0, n - 1)  # lax.switch clamps its index
    results = [_eval(b.jaxpr, b.consts, list(ops), list(points[1:]))[0] for b in branches]
    outs = []
    for j in range(len(results[0])):
        dt = jnp.result_type(results[0][j][0])
        shape = jnp.shape(results[0][j][0])
        lo, hi = jnp.full(shape, _top(dt), dt), jnp.full(shape, _bottom(dt), dt)
        for k, r in enumerate(results):
            reach = (il <= k) & (k <= ih)
            lo = jnp.where(reach, jnp.minimum(lo, r[j][0]), lo)
            hi = jnp.where(reach, jnp.maximum(hi, r[j][1]), hi)
        outs.append((lo, hi))
    return outs, [False] * len(outs)


def interval_bounds(fn, lo, hi):
    """Sound (lo, hi) of fn over the box [lo, hi].

    lo, hi: (n,) the box (in fn's units); fn maps one (n,) vector to one array (any shape);
    returns two float arrays of fn's output shape with lo <= fn(x) <= hi for every x in the
    box, rounded outward. Jit- and vmap-able over batches of boxes. Raises
    UnsupportedPrimitive (a ValueError) naming a primitive with no sound rule.
    """
    lo = jnp.asarray(lo)
    hi = jnp.asarray(hi)
    closed = jax.make_jaxpr(fn)(lo)
    outs, _ = _eval(closed.jaxpr, closed.consts, [(lo, hi)], [False])
    if len(outs) != 1:
        raise ValueError(f"interval_bounds needs a function with one array output, this one has {len(outs)}")
    olo, ohi = outs[0]
    dt = jnp.result_type(olo, jnp.float32)
    olo, ohi = jnp.asarray(olo, dt), jnp.asarray(ohi, dt)
    # a NaN end comes from inf - inf or 0 * inf between unbounded ends: unbounded is sound
    olo, ohi = _nan_to(olo, -jnp.inf), _nan_to(ohi, jnp.inf)
    # outward rounding: the rules evaluate endpoints in floating point
    pad = lambda v: 4 * jnp.finfo(dt).eps * (1 + jnp.abs(v))
    return olo - pad(olo), ohi + pad(ohi)


def depends_on_time(fn, n: int, params=None) -> bool:
    """Whether ``fn(x, t[, params])`` (x (n,), t a scalar in s) structurally depends on t (a
    sound over-approximation: False only when no output can depend on t).

    Walks the jaxpr: an output depends on t if any equation on a path from t to it
    consumes it. Higher-order primitives count as depending on all their inputs.
    """
    x = jnp.zeros((n,), jnp.float32)
    args = () if params is None else (params,)
    closed = jax.make_jaxpr(lambda t: fn(x, t, *args))(jnp.float32(0.0))
    jaxpr = closed.jaxpr
    dep = {id(jaxpr.invars[0])}
    for eqn in jaxpr.eqns:
        if any(id(v) in dep for v in eqn.invars if not hasattr(v, "val")):
            dep.update(id(v) for v in eqn.outvars)
    return any(id(v) in dep for v in jaxpr.outvars if not hasattr(v, "val"))
