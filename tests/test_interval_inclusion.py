"""The natural interval inclusion (bounds/interval.py) against dense sampling.

Laws are drawn by hypothesis from a grammar of the primitives the interpreter has rules for
(arithmetic, the elementary functions, min/max/clip, where on comparisons and their boolean
combinations, table lookups indexed by the floor of an affine form in every indexing mode,
float/int conversions, integer division and wrap-around, argmax, sort, cumsum, sums and
products, matrix products, N-way select, lax.cond) and evaluated over random boxes in 1-3 dimensions, some of them degenerate in some
components. The bounds must contain the law's value at every corner and at random points of
the box, with lo <= hi and both finite (the grammar never leaves a primitive's domain).
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rovercore.interval import UnsupportedPrimitive, interval_bounds

_UNARY = {
    "neg": lambda v: -v, "tanh": jnp.tanh, "sin": jnp.sin, "cos": jnp.cos,
    "exp": lambda v: jnp.exp(jnp.clip(v, -4.0, 4.0)), "abs": jnp.abs, "square": jnp.square,
    "cube": lambda v: v ** 3, "floor": jnp.floor, "ceil": jnp.ceil, "round": jnp.round, "sign": jnp.sign,
    "atan": jnp.arctan, "sqrt": lambda v: jnp.sqrt(jnp.abs(v)),
    "trunc_int": lambda v: v.astype(jnp.int32).astype(jnp.float32),
    "wrap_int8": lambda v: jnp.floor(v * 40).astype(jnp.int32).astype(jnp.int8).astype(jnp.float32),
    "uint8": lambda v: (v * 50).astype(jnp.uint8).astype(jnp.float32),
    "int_floordiv": lambda v: (jnp.floor(v * 3).astype(jnp.int32) // 2).astype(jnp.float32),
    "int_mod": lambda v: (jnp.floor(v * 3).astype(jnp.int32) % 3).astype(jnp.float32),
    "nonzero": lambda v: jnp.round(v).astype(bool).astype(jnp.float32),
}
_BINARY = {
    "add": jnp.add, "sub": jnp.subtract, "mul": jnp.multiply, "min": jnp.minimum, "max": jnp.maximum,
    "div": lambda a, b: a / (1.0 + b * b),
    # integer division and rem by a box-dependent divisor, 0 included (XLA: x / 0 = -1, rem(x, 0) = x)
    "int_div": lambda a, b: jax.lax.div(jnp.floor(3 * a).astype(jnp.int32),
                                        jnp.floor(2 * b).astype(jnp.int32)).astype(jnp.float32),
    "int_rem": lambda a, b: jax.lax.rem(jnp.floor(3 * a).astype(jnp.int32),
                                        jnp.floor(2 * b).astype(jnp.int32)).astype(jnp.float32),
}
_CMP = {"lt": jnp.less, "le": jnp.less_equal, "gt": jnp.greater, "ge": jnp.greater_equal,
        "eq": lambda a, b: jnp.round(a) == jnp.round(b), "ne": lambda a, b: jnp.round(a) != jnp.round(b)}
_LOOKUP_MODES = ["index", "clip_then_index", "take_clip", "take_fill", "dynamic_slice"]

_small = st.floats(-2.0, 2.0, allow_nan=False, width=32)


@st.composite
def _pred(draw, depth):
    kind = draw(st.sampled_from(["cmp", "cmp", "and", "or", "not"] if depth > 0 else ["cmp"]))
    if kind == "cmp":
        return ("cmp", draw(st.sampled_from(sorted(_CMP))), draw(_expr(depth - 1)), draw(_expr(depth - 1)))
    if kind == "not":
        return ("not", draw(_pred(depth - 1)))
    return (kind, draw(_pred(depth - 1)), draw(_pred(depth - 1)))


@st.composite
def _expr(draw, depth, n=None):
    n = n if n is not None else draw(st.shared(st.integers(1, 3), key="n"))
    leaves = ["x", "x", "c"]
    nodes = (["unary", "binary", "binary", "clip", "where", "lookup", "lookup2", "mod", "pow", "argmax",
              "sort", "cumsum", "select3", "cond", "dot", "reduce"] if depth > 0 else [])
    kind = draw(st.sampled_from(leaves + nodes * 2))
    sub = lambda: draw(_expr(depth - 1, n))
    if kind == "x":
        return ("x", draw(st.integers(0, n - 1)))
    if kind == "c":
        return ("c", draw(_small))
    if kind == "unary":
        return ("unary", draw(st.sampled_from(sorted(_UNARY))), sub())
    if kind == "binary":
        return ("binary", draw(st.sampled_from(sorted(_BINARY))), sub(), sub())
    if kind == "clip":
        a, b = sorted([draw(_small), draw(_small)])
        return ("clip", sub(), a, b)
    if kind == "where":
        return ("where", draw(_pred(min(depth - 1, 1))), sub(), sub())
    if kind == "lookup":
        size = draw(st.integers(1, 9))
        table = tuple(draw(st.lists(_small, min_size=size, max_size=size)))
        return ("lookup", draw(st.sampled_from(_LOOKUP_MODES)), table, draw(_small), draw(_small), sub())
    if kind == "lookup2":
        rows, cols = draw(st.integers(1, 4)), draw(st.integers(1, 4))
        table = tuple(tuple(draw(st.lists(_small, min_size=cols, max_size=cols))) for _ in range(rows))
        return ("lookup2", table, sub(), sub())
    if kind == "mod":
        return ("mod", sub(), draw(st.sampled_from([0.7, 1.5, -1.0, 2.0])))
    if kind == "pow":
        return ("pow", sub(), draw(st.sampled_from([0.5, 1.5, 2.5])))
    if kind in ("argmax", "sort"):
        return (kind, draw(st.integers(0, 2)), sub(), sub(), sub())
    if kind == "cumsum":
        return ("cumsum", sub(), sub())
    if kind == "dot":
        weights = tuple(tuple(draw(st.lists(_small, min_size=3, max_size=3))) for _ in range(2))
        return ("dot", weights, sub(), sub(), sub())
    if kind == "reduce":
        return ("reduce", draw(st.sampled_from(["sum", "prod", "max", "min"])), sub(), sub(), sub())
    if kind == "select3":
        return ("select3", sub(), sub(), sub(), sub())
    return ("cond", draw(_pred(0)), sub(), sub())


def _build(e):
    """The law of an expression: a function of x (n,) float32 -> a float32 scalar."""
    kind = e[0]
    if kind == "x":
        return lambda x: x[e[1]]
    if kind == "c":
        return lambda x: jnp.float32(e[1])
    if kind == "unary":
        f, a = _UNARY[e[1]], _build(e[2])
        return lambda x: f(a(x))
    if kind == "binary":
        f, a, b = _BINARY[e[1]], _build(e[2]), _build(e[3])
        return lambda x: f(a(x), b(x))
    if kind == "clip":
        a = _build(e[1])
        return lambda x: jnp.clip(a(x), e[2], e[3])
    if kind == "where":
        p, a, b = _build_pred(e[1]), _build(e[2]), _build(e[3])
        return lambda x: jnp.where(p(x), a(x), b(x))
    if kind == "lookup":
        mode, table, s, o, a = e[1], jnp.asarray(e[2], jnp.float32), e[3], e[4], _build(e[5])
        index = lambda x: jnp.floor(s * a(x) + o).astype(jnp.int32)
        if mode == "index":  # negative indices wrap once, the rest is clamped
            return lambda x: table[index(x)]
        if mode == "clip_then_index":
            return lambda x: table[jnp.clip(index(x), 0, table.shape[0] - 1)]
        if mode == "take_clip":
            return lambda x: jnp.take(table, index(x), mode="clip")
        if mode == "take_fill":
            return lambda x: jnp.take(table, index(x), mode="fill", fill_value=7.0)
        width = min(2, table.shape[0])
        return lambda x: jax.lax.dynamic_slice(table, (index(x),), (width,)).sum()
    if kind == "lookup2":
        table = jnp.asarray(e[1], jnp.float32)
        a, b = _build(e[2]), _build(e[3])
        return lambda x: table[jnp.floor(a(x)).astype(jnp.int32), jnp.floor(2 * b(x)).astype(jnp.int32)]
    if kind == "mod":
        a = _build(e[1])
        return lambda x: a(x) % e[2]
    if kind == "pow":
        a = _build(e[1])
        return lambda x: jnp.abs(a(x)) ** e[2]
    if kind == "argmax":
        fs = [_build(s) for s in e[2:]]
        return lambda x: jnp.argmax(jnp.stack([f(x) for f in fs])).astype(jnp.float32)
    if kind == "sort":
        k, fs = e[1], [_build(s) for s in e[2:]]
        return lambda x: jnp.sort(jnp.stack([f(x) for f in fs]))[k]
    if kind == "cumsum":
        fs = [_build(s) for s in e[1:]]
        return lambda x: jnp.cumsum(jnp.stack([f(x) for f in fs]))[-1]
    if kind == "dot":
        w, fs = jnp.asarray(e[1], jnp.float32), [_build(s) for s in e[2:]]
        return lambda x: jnp.tanh(w @ jnp.stack([f(x) for f in fs])).sum()
    if kind == "reduce":
        op, fs = getattr(jnp, e[1]), [_build(s) for s in e[2:]]
        return lambda x: op(jnp.stack([f(x) for f in fs]))
    if kind == "select3":
        i, fs = _build(e[1]), [_build(s) for s in e[2:]]
        return lambda x: jax.lax.select_n(jnp.clip(jnp.floor(i(x)), 0, 2).astype(jnp.int32), *[f(x) for f in fs])
    if kind == "cond":
        p, a, b = _build_pred(e[1]), _build(e[2]), _build(e[3])
        return lambda x: jax.lax.cond(p(x), a, b, x)
    raise AssertionError(kind)


def _build_pred(p):
    if p[0] == "cmp":
        f, a, b = _CMP[p[1]], _build(p[2]), _build(p[3])
        return lambda x: f(a(x), b(x))
    if p[0] == "not":
        q = _build_pred(p[1])
        return lambda x: ~q(x)
    q, r = _build_pred(p[1]), _build_pred(p[2])
    return (lambda x: q(x) & r(x)) if p[0] == "and" else (lambda x: q(x) | r(x))


@st.composite
def _box(draw):
    n = draw(st.shared(st.integers(1, 3), key="n"))
    centre = np.array(draw(st.lists(st.floats(-3, 3, width=32), min_size=n, max_size=n)), np.float32)
    # some components degenerate: the box is a point, a segment or a face there
    width = np.array(draw(st.lists(st.one_of(st.just(0.0), st.floats(0, 2, width=32)), min_size=n, max_size=n)),
                     np.float32)
    return centre - width / 2, centre + width / 2, draw(st.integers(0, 2**31 - 1))


def _samples(lo, hi, seed, k=256):
    corners = np.array(list(itertools.product(*zip(lo, hi))), np.float32)
    u = np.random.default_rng(seed).uniform(size=(k, lo.size)).astype(np.float32)
    inner = np.clip(lo + u * (hi - lo), lo, hi)  # float32, inside the box exactly
    return np.concatenate([corners, inner])


def _check(expr, box):
    lo, hi, seed = box
    f = _build(expr)
    # one compiled program per law: faster than op-by-op dispatch of many small shapes
    args = (jnp.asarray(lo), jnp.asarray(hi), jnp.asarray(_samples(lo, hi, seed)))
    run = jax.jit(lambda a, b, pts: (interval_bounds(f, a, b), jax.vmap(f)(pts))).lower(*args).compile(
        compiler_options={"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True})
    (blo, bhi), ys = run(*args)
    blo, bhi, ys = np.asarray(blo), np.asarray(bhi), np.asarray(ys)
    assert np.all(np.isfinite(ys)), "the grammar stays inside every primitive's domain"
    assert np.isfinite(blo) and np.isfinite(bhi), (expr, lo, hi, blo, bhi)
    assert blo <= bhi, (expr, lo, hi, blo, bhi)
    assert ys.min() >= blo and ys.max() <= bhi, (expr, lo, hi, blo, bhi, ys.min(), ys.max())


_FAST = settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
_SLOW = settings(max_examples=1000, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@_FAST
@given(_expr(3), _box())
def test_bounds_contain_sampled_values_of_random_laws(expr, box):
    _check(expr, box)


@pytest.mark.slow
@_SLOW
@given(_expr(4), _box())
def test_bounds_contain_sampled_values_of_random_laws_many(expr, box):
    _check(expr, box)


def test_lookup_bounds_are_the_reachable_entries():
    # a table lookup over an index interval: the min/max of the entries it reaches, with
    # out-of-range indices clamped; a lookup at a point is the entry itself
    table = jnp.asarray([0.0, 5.0, -3.0, 1.0, 2.0])
    law = lambda x: table[jnp.clip(jnp.floor(x[0]).astype(jnp.int32), 0, 4)]
    lo, hi = interval_bounds(law, jnp.asarray([2.5]), jnp.asarray([4.5]))
    assert np.isclose(lo, -3.0, atol=1e-5) and np.isclose(hi, 2.0, atol=1e-5)
    lo, hi = interval_bounds(law, jnp.asarray([7.0]), jnp.asarray([9.0]))
    assert np.isclose(lo, 2.0, atol=1e-5) and np.isclose(hi, 2.0, atol=1e-5)
    lo, hi = interval_bounds(law, jnp.asarray([1.2]), jnp.asarray([1.2]))
    assert np.isclose(lo, 5.0, atol=1e-5) and np.isclose(hi, 5.0, atol=1e-5)


def test_undecided_predicate_takes_the_hull_of_both_cases():
    law = lambda x: jnp.where(x[0] > 0, 10.0 + x[1], -10.0 - x[1])
    lo, hi = interval_bounds(law, jnp.asarray([-1.0, 0.0]), jnp.asarray([1.0, 1.0]))
    assert np.isclose(lo, -11.0, atol=1e-4) and np.isclose(hi, 11.0, atol=1e-4)
    lo, hi = interval_bounds(law, jnp.asarray([0.5, 0.0]), jnp.asarray([1.0, 1.0]))  # decided
    assert np.isclose(lo, 10.0, atol=1e-4) and np.isclose(hi, 11.0, atol=1e-4)


def test_interval_bounds_jit_and_vmap_over_boxes_agree_with_eager():
    table = jnp.linspace(-1.0, 1.0, 7) ** 3
    law = lambda x: jnp.atleast_1d(table[jnp.floor(3 * x[0] + 3).astype(jnp.int32)] + jnp.sin(x[1]))
    los = jnp.asarray([[-0.9, 0.0], [0.1, -2.0], [0.5, 1.0]])
    his = los + jnp.asarray([[0.5, 0.3], [0.0, 1.0], [0.4, 0.0]])
    blo, bhi = jax.jit(jax.vmap(lambda a, b: interval_bounds(law, a, b)))(los, his)
    for k in range(3):
        elo, ehi = interval_bounds(law, los[k], his[k])
        np.testing.assert_allclose(blo[k], elo, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(bhi[k], ehi, rtol=1e-6, atol=1e-6)


_REFUSED = {
    "scan": lambda x: jax.lax.fori_loop(0, 3, lambda i, y: y * x[0], 1.0),
    "while": lambda x: jax.lax.while_loop(lambda y: y < 10.0, lambda y: y + 1.0 + x[0] ** 2, 0.0),
    "cumprod": lambda x: jnp.cumprod(x)[-1],
    "and": lambda x: (jnp.floor(x[0]).astype(jnp.int32) & 3).astype(jnp.float32),
    "sort": lambda x: jnp.argsort(x)[0].astype(jnp.float32),
    "scatter": lambda x: jnp.zeros(4).at[jnp.floor(x[0]).astype(jnp.int32)].set(1.0).sum(),
    "gather": lambda x: jnp.take(jnp.arange(70_000.0), jnp.floor(x[0]).astype(jnp.int32), mode="clip"),
}


@pytest.mark.parametrize("name", sorted(_REFUSED))
def test_primitives_without_a_rule_are_refused_by_name(name):
    with pytest.raises(UnsupportedPrimitive, match=f"primitive '{name}'") as info:
        interval_bounds(_REFUSED[name], jnp.asarray([0.0, 1.0]), jnp.asarray([2.0, 1.5]))
    msg = str(info.value)
    # the interpreter serves control laws and error bounds: the advice names both
    assert "monotone=True" in msg and "error bound" in msg


def test_refused_primitives_with_constant_inputs_are_evaluated():
    # a loop over constants is a point: evaluated by the primitive itself, not refused
    law = lambda x: x[0] + jax.lax.while_loop(lambda y: y < 10.0, lambda y: y + 3.0, 0.0)
    lo, hi = interval_bounds(law, jnp.asarray([0.0]), jnp.asarray([1.0]))
    assert np.isclose(lo, 12.0, atol=1e-4) and np.isclose(hi, 13.0, atol=1e-4)


def test_error_sup_of_a_callable_written_with_stack():
    from rovercore.perception import error_sup

    err = lambda t: jnp.stack([0.1 + 0.05 * t, 0.2 * jnp.abs(jnp.sin(3.0 * t))])
    sup = error_sup(err, 0.0, 1.0, 2)
    ts = np.linspace(0.0, 1.0, 2001)
    dense = np.array([[0.1 + 0.05 * t, 0.2 * abs(np.sin(3.0 * t))] for t in ts]).max(0)
    assert np.all(sup >= dense - 1e-6)
    assert np.all(sup <= dense + 0.05)  # 32 sub-intervals: close to the sampled sup


def test_a_product_of_one_variable_with_itself_is_a_square():
    # x * x traced as mul of one variable: its enclosure is [0, 1] on [-1, 1] (the corner
    # products of independent copies give [-1, 1]), so x / (1 + x * x) has finite bounds
    lo, hi = interval_bounds(lambda x: x * x, jnp.asarray([-1.0]), jnp.asarray([1.0]))
    assert float(lo[0]) <= 0.0 and abs(float(lo[0])) < 1e-6 and 1.0 <= float(hi[0]) < 1.0 + 1e-5
    lo, hi = interval_bounds(lambda x: x / (1.0 + x * x), jnp.asarray([-1.0]), jnp.asarray([1.0]))
    assert np.isfinite(lo[0]) and np.isfinite(hi[0]) and float(lo[0]) <= -0.5 and float(hi[0]) >= 0.5
    lo, hi = interval_bounds(lambda x: jnp.atleast_1d(x[0] * x[1]), jnp.asarray([-1.0, -1.0]),
                             jnp.asarray([1.0, 1.0]))
    assert float(lo[0]) <= -1.0 and float(hi[0]) >= 1.0  # two variables: still the corner products
