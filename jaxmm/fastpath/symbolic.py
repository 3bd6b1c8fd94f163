"""Evaluate a jaxpr on SymPy expressions: the closed form of a traced JAX function.

Every array value of the jaxpr becomes a NumPy object array of SymPy
expressions (one per element), so matrix algebra is written out element by
element and SymPy's automatic simplification drops what autodiff and the
generic reduction produce but never need: products with structural zeros,
``x * 1``, ``x - x``, repeated subexpressions of Jacobians. Small linear
solves are done in closed form here (see :func:`solve`).

Only the primitives the project's models and controllers use are supported;
anything else raises :class:`Unsupported`, and the caller keeps the autodiff
path. Non-smooth primitives (comparisons, select, max, rem, ...) become the
opaque functions below, which fold when their arguments are numbers, so no
SymPy assumption machinery is involved.
"""

from __future__ import annotations

import math
import operator
import threading
from fractions import Fraction

import numpy as np
import sympy as sp

from .unsupported import Unsupported  # noqa: F401 - raised here, and S.Unsupported elsewhere

# --- opaque functions (printed by jaxmm.fastpath.emit) -------------------------------------------------


def _num(a):
    return a.is_Number or a in (sp.true, sp.false)


def _val(a):
    if a is sp.true:
        return True
    if a is sp.false:
        return False
    return float(a)


class _Op(sp.Function):
    """An elementwise function SymPy must not reason about; folds on numeric arguments."""

    fold = None  # callable on Python numbers, or None

    @classmethod
    def eval(cls, *args):
        if cls.fold is not None and all(_num(a) for a in args):
            return number(cls.fold(*[_val(a) for a in args]))
        return None


def _op(name: str, fold, doc: str | None = None) -> type:
    """An opaque elementwise function ``name`` that folds with ``fold`` on numeric arguments."""
    return type(name, (_Op,), {"fold": staticmethod(fold), "__doc__": doc})


def _predicate(name: str, test) -> type:
    return _op(name, lambda *a: bool(test(*a)))


Lt, Le, Gt, Ge = (_predicate(n, f) for n, f in (("Lt", operator.lt), ("Le", operator.le), ("Gt", operator.gt),
                                                 ("Ge", operator.ge)))  # fmt: skip
Eq, Ne = _predicate("Eq", operator.eq), _predicate("Ne", operator.ne)


class And(_Op):
    @classmethod
    def eval(cls, a, b):
        if a is sp.false or b is sp.false:
            return sp.false
        if a is sp.true:
            return b
        if b is sp.true:
            return a
        return None


class Or(_Op):
    @classmethod
    def eval(cls, a, b):
        if a is sp.true or b is sp.true:
            return sp.true
        if a is sp.false:
            return b
        if b is sp.false:
            return a
        return None


class Not(_Op):
    @classmethod
    def eval(cls, a):
        if a in (sp.true, sp.false):
            return sp.false if a is sp.true else sp.true
        return None


class Select(_Op):
    """Select(pred, on_true, on_false)."""

    @classmethod
    def eval(cls, p, t, f):
        if p is sp.true:
            return t
        if p is sp.false:
            return f
        if t == f:
            return t
        return None


Max, Min, Abs = _op("Max", max), _op("Min", min), _op("Abs", abs)
Sign = _op("Sign", lambda a: float(np.sign(a)))
Fmod = _op("Fmod", math.fmod, "C fmod (lax.rem): the sign of the dividend.")
Atan2, Atan = _op("Atan2", math.atan2), _op("Atan", math.atan)
Acos, Asin = _op("Acos", math.acos), _op("Asin", math.asin)
Floor = _op("Floor", math.floor)
# Opaque, not sympy.sqrt: SymPy's Pow(Add, 1/2) asks its assumption system whether the base is real or positive,
# which for these expressions took most of a derivation (measured: 55 of 63 s for the (nh,nh) dynamic loop);
# opaque, the generated code also takes the square roots the traced function takes.
Sqrt = _op("Sqrt", lambda a: math.sqrt(a) if a >= 0 else math.nan)
IsFinite = _predicate("IsFinite", math.isfinite)
# Integer bit operations (flag masks): their values are integers held exactly (the C kernels keep them as doubles).
BitOr = _op("BitOr", lambda a, b: int(a) | int(b))
BitAnd = _op("BitAnd", lambda a, b: int(a) & int(b))


def number(v):
    """A SymPy number for a Python/NumPy scalar: dyadic rationals exactly (so 1.0 * x is x), else a
    53-bit Float (so folding rounds like float64)."""
    if isinstance(v, bool | np.bool_):
        return sp.true if v else sp.false
    if isinstance(v, int | np.integer):
        return sp.Integer(int(v))
    v = float(v)
    if not math.isfinite(v):
        return {math.inf: sp.oo, -math.inf: -sp.oo}.get(v, sp.nan)
    fr = Fraction(v)
    if fr.denominator <= 1 << 12 and abs(fr.numerator) <= 1 << 40:
        return sp.Rational(fr.numerator, fr.denominator)
    return sp.Float(v, precision=53)


def constant(value) -> np.ndarray:
    """An object array of SymPy numbers for a concrete array."""
    a = np.asarray(value)
    out = np.empty(a.shape, dtype=object)
    for idx in np.ndindex(a.shape):
        out[idx] = number(a[idx].item())
    return out


# --- closed-form linear algebra -----------------------------------------------------------------------


def _det(A):
    n = A.shape[0]
    if n == 1:
        return A[0, 0]
    if n == 2:
        return A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
    return sum(((-1) ** j) * A[0, j] * _det(np.delete(np.delete(A, 0, 0), j, 1)) for j in range(n) if A[0, j] != 0)


def _blocks(A):
    """Index groups of the block-diagonal structure of A (connected components of its nonzeros)."""
    n = A.shape[0]
    parent = list(range(n))

    def find(i):
        while parent[i] != i:
            i = parent[i]
        return i

    for i in range(n):
        for j in range(n):
            if A[i, j] != 0 or A[j, i] != 0:
                parent[find(i)] = find(j)
    groups: dict[int, list[int]] = {}
    for i in range(n):
        groups.setdefault(find(i), []).append(i)
    return list(groups.values())


def solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x = A^-1 b for a small symbolic square A (n, n) and b (n,) or (n, k).

    A is split into its structural diagonal blocks; blocks of size <= 3 are
    solved by Cramer's rule (exact wherever det != 0, no pivoting needed);
    larger blocks by Gaussian elimination in natural order without pivoting,
    which is exact for the symmetric positive definite inertia Q* (the only
    such block in this project: B* is block diagonal with 2x2 blocks). The
    fast path that uses this is checked against the LU-with-pivoting
    reference at random states (tests/test_fast.py).
    """
    b2 = b.reshape(b.shape[0], -1)
    x = np.empty(b2.shape, dtype=object)
    for idx in _blocks(A):
        Ab, bb = A[np.ix_(idx, idx)], b2[idx]
        n = len(idx)
        if n <= 3:
            d = _det(Ab)
            inv_d = 1 / d
            for j in range(n):
                Aj = Ab.copy()
                for col in range(bb.shape[1]):
                    Aj[:, j] = bb[:, col]
                    x[idx[j], col] = _det(Aj) * inv_d
        else:
            M = np.concatenate([Ab, bb], axis=1).copy()
            for k in range(n):
                inv_p = 1 / M[k, k]
                for i in range(k + 1, n):
                    if M[i, k] != 0:
                        f = M[i, k] * inv_p
                        M[i, k:] = M[i, k:] - f * M[k, k:]
            sol = np.empty(bb.shape, dtype=object)
            for i in reversed(range(n)):
                sol[i] = (M[i, n:] - M[i, i + 1 : n] @ sol[i + 1 :] if i + 1 < n else M[i, n:]) / M[i, i]
            x[idx] = sol
    return x.reshape(b.shape)


def cholesky(A: np.ndarray) -> np.ndarray:
    n = A.shape[0]
    L = np.full((n, n), sp.Integer(0), dtype=object)
    for j in range(n):
        s = A[j, j] - sum(L[j, k] ** 2 for k in range(j))
        L[j, j] = Sqrt(s)
        inv = 1 / L[j, j]
        for i in range(j + 1, n):
            L[i, j] = (A[i, j] - sum(L[i, k] * L[j, k] for k in range(j))) * inv
    return L


def triangular_solve(a, b, *, left_side, lower, transpose_a, unit_diagonal):
    """lax.triangular_solve on object arrays (no batch dimensions)."""
    if not left_side:  # x a = b  <=>  a^T x^T = b^T
        return triangular_solve(a, b.T, left_side=True, lower=lower, transpose_a=not transpose_a,
                                unit_diagonal=unit_diagonal).T  # fmt: skip
    T = a.T if transpose_a else a
    low = lower != transpose_a
    n = T.shape[0]
    x = np.empty(b.shape, dtype=object)
    order = range(n) if low else reversed(range(n))
    for i in order:
        known = range(i) if low else range(i + 1, n)
        r = b[i].copy()
        for k in known:
            r = r - T[i, k] * x[k]
        x[i] = r if unit_diagonal else r / T[i, i]
    return x


# --- the interpreter ------------------------------------------------------------------------------------


def _unary(f):
    return lambda x, **_: np.vectorize(f, otypes=[object])(x)


def _binary(f):
    return lambda x, y, **_: np.vectorize(f, otypes=[object])(x, y)


def _integer_pow(x, *, y):
    return np.vectorize(lambda a: a**y, otypes=[object])(x)


def _convert(x, *, new_dtype, _src_kind="f", **_):
    kind = np.dtype(new_dtype).kind
    if kind in "iu" and _src_kind in "iu":  # integer to integer (int32 step indices, flag masks): the same value
        return x
    if kind == "b":
        return np.vectorize(lambda a: Ne(a, 0), otypes=[object])(x)

    def conv(a):
        if a in (sp.true, sp.false) or isinstance(a, Lt | Le | Gt | Ge | Eq | Ne | And | Or | Not | IsFinite):
            return Select(a, sp.Integer(1), sp.Integer(0))
        if kind in "iu" and not a.is_Number:
            raise Unsupported("float -> integer conversion of a symbolic value")
        return sp.Integer(int(a)) if kind in "iu" else a

    out = np.vectorize(conv, otypes=[object])(x)
    # an unchanged value keeps its array object (so identity-based folds see through dtype casts)
    return x if all(o is a for o, a in zip(out.flat, x.flat, strict=True)) else out


def _select_n(pred, *cases):
    if len(cases) != 2:
        raise Unsupported("select_n with more than two cases")
    return np.vectorize(lambda p, f, t: Select(_as_bool(p), t, f), otypes=[object])(pred, *cases)


def _as_bool(p):
    if p.is_Number:
        return sp.true if p != 0 else sp.false
    return p


# Results of closed-form solves, id(x) -> (A, b, x): lets A @ solve(A, b) fold to b exactly (the
# computed torque tau = B*^-1 r fed back through B* tau in the plant), instead of multiplying out
# Cramer's rule. Identity (not equality) of the arrays: the jaxpr's own variables, read from the env.
# Per thread, so evaluations on different threads do not see each other's solves.
_STATE = threading.local()


def _solved() -> dict:
    if not hasattr(_STATE, "solved"):
        _STATE.solved = {}
    return _STATE.solved


def _dot_general(x, y, *, dimension_numbers, **_):
    (lc, rc), (lb, rb) = dimension_numbers
    hit = _solved().get(id(y))
    if hit is not None and hit[0] is x and hit[2] is y and x.ndim == 2 and y.ndim == 1 and not lb:
        if tuple(lc) == (1,) and tuple(rc) == (0,):
            return hit[1]
    letters = iter("abcdefghijklmnopqrstuvwxyz")
    xs = [None] * x.ndim
    ys = [None] * y.ndim
    for i, j in zip(lb, rb, strict=True):
        xs[i] = ys[j] = next(letters)
    for i, j in zip(lc, rc, strict=True):
        xs[i] = ys[j] = next(letters)
    for i in range(x.ndim):
        xs[i] = xs[i] or next(letters)
    for j in range(y.ndim):
        ys[j] = ys[j] or next(letters)
    out = [xs[i] for i in lb] + [xs[i] for i in range(x.ndim) if i not in lb and i not in lc]
    out += [ys[j] for j in range(y.ndim) if j not in rb and j not in rc]
    spec = f"{''.join(xs)},{''.join(ys)}->{''.join(out)}"
    if x.size == 0 or y.size == 0:
        shape = tuple(np.einsum(spec, np.zeros(x.shape), np.zeros(y.shape)).shape)
        return np.full(shape, sp.Integer(0), dtype=object)
    return _obj(np.einsum(spec, x, y))


def _obj(a):
    a = np.asarray(a, dtype=object)
    if a.ndim == 0:
        return np.array(sp.sympify(a.item()), dtype=object)
    return a


def _broadcast_in_dim(x, *, shape, broadcast_dimensions, **_):
    expanded = np.expand_dims(x, [d for d in range(len(shape)) if d not in broadcast_dimensions])
    return np.broadcast_to(expanded, shape).copy()


def _pad(x, padval, *, padding_config):
    out = x
    pv = padval.item()
    for axis, (lo, hi, interior) in enumerate(padding_config):
        if interior:
            parts = []
            for k in range(out.shape[axis]):
                parts.append(np.take(out, [k], axis=axis))
                if k < out.shape[axis] - 1:
                    shp = list(out.shape)
                    shp[axis] = interior
                    parts.append(np.full(shp, pv, dtype=object))
            out = np.concatenate(parts, axis=axis)
        for n, at_end in ((lo, False), (hi, True)):
            if n > 0:
                shp = list(out.shape)
                shp[axis] = n
                fill = np.full(shp, pv, dtype=object)
                out = np.concatenate([out, fill] if at_end else [fill, out], axis=axis)
            elif n < 0:
                sl = [slice(None)] * out.ndim
                sl[axis] = slice(None, n) if at_end else slice(-n, None)
                out = out[tuple(sl)]
    return out


def _cumulative(op):
    def rule(x, *, axis, reverse):
        y = np.flip(x, axis) if reverse else x
        y = np.moveaxis(y, axis, 0).copy()
        for k in range(1, y.shape[0]):
            y[k] = op(y[k - 1], y[k])
        y = np.moveaxis(y, 0, axis)
        return np.flip(y, axis).copy() if reverse else y.copy()

    return rule


def _reduce(op):
    def rule(x, *, axes, **_):
        if not axes:
            return x
        out = np.moveaxis(x, axes, list(range(len(axes))))
        flat = out.reshape(-1, *out.shape[len(axes) :])
        acc = flat[0]
        for k in range(1, flat.shape[0]):
            acc = op(acc, flat[k])
        return _obj(acc)

    return rule


def _slice(x, *, start_indices, limit_indices, strides):
    strides = strides or (1,) * x.ndim
    return x[tuple(slice(s, e, st) for s, e, st in zip(start_indices, limit_indices, strides, strict=True))].copy()


def _iota(*, dtype, shape, dimension, **_):
    idx = np.indices(shape)[dimension]
    return constant(idx.astype(dtype))


def _split(x, *, sizes, axis):
    return [p.copy() for p in np.split(x, np.cumsum(sizes)[:-1], axis=axis)]


def _sort(*operands, dimension, num_keys, **_):
    if all(all(e.is_Number for e in o.flat) for o in operands):
        keys = np.vectorize(float)(operands[0])
        order = np.argsort(keys, axis=dimension, kind="stable")
        return [np.take_along_axis(o, order, axis=dimension) for o in operands]
    raise Unsupported("sort of symbolic values")


_max = np.vectorize(lambda a, b: Max(a, b), otypes=[object])
_min = np.vectorize(lambda a, b: Min(a, b), otypes=[object])
_or = np.vectorize(lambda a, b: Or(a, b), otypes=[object])
_and = np.vectorize(lambda a, b: And(a, b), otypes=[object])
_bitor = np.vectorize(lambda a, b: BitOr(a, b), otypes=[object])
_bitand = np.vectorize(lambda a, b: BitAnd(a, b), otypes=[object])
# Primitives whose meaning depends on the dtype: logical on booleans, bitwise on integers.
_INTEGER_RULES = {"or": _binary(BitOr), "and": _binary(BitAnd), "reduce_or": None, "reduce_and": None}

RULES = {
    "neg": _unary(lambda a: -a),
    "sin": _unary(sp.sin),
    "cos": _unary(sp.cos),
    "tan": _unary(sp.tan),
    "exp": _unary(sp.exp),
    "log": _unary(sp.log),
    "tanh": _unary(sp.tanh),
    "sqrt": _unary(Sqrt),
    "rsqrt": _unary(lambda a: 1 / Sqrt(a)),
    "abs": _unary(Abs),
    "sign": _unary(Sign),
    "floor": _unary(Floor),
    "acos": _unary(Acos),
    "asin": _unary(Asin),
    "atan": _unary(Atan),
    "square": _unary(lambda a: a**2),
    "not": _unary(Not),
    "is_finite": _unary(IsFinite),
    "stop_gradient": lambda x: x,  # the same array object: keeps A @ solve(A, b) recognisable
    "add": _binary(lambda a, b: a + b),
    "add_any": _binary(lambda a, b: a + b),
    "sub": _binary(lambda a, b: a - b),
    "mul": _binary(lambda a, b: a * b),
    "div": _binary(lambda a, b: a / b),
    "pow": _binary(lambda a, b: a**b),
    "max": _binary(Max),
    "min": _binary(Min),
    "rem": _binary(Fmod),
    "atan2": _binary(Atan2),
    "lt": _binary(Lt),
    "le": _binary(Le),
    "gt": _binary(Gt),
    "ge": _binary(Ge),
    "eq": _binary(Eq),
    "ne": _binary(Ne),
    "and": _binary(And),
    "or": _binary(Or),
    "integer_pow": _integer_pow,
    "convert_element_type": _convert,
    "select_n": _select_n,
    "dot_general": _dot_general,
    "broadcast_in_dim": _broadcast_in_dim,
    "reshape": lambda x, *, new_sizes, **_: x.reshape(new_sizes),
    "squeeze": lambda x, *, dimensions: np.squeeze(x, axis=tuple(dimensions)).copy(),
    "expand_dims": lambda x, *, dimensions: np.expand_dims(x, dimensions),
    "transpose": lambda x, *, permutation: np.transpose(x, permutation).copy(),
    "concatenate": lambda *xs, dimension: np.concatenate(xs, axis=dimension),
    "stack": lambda *xs, axis: np.stack(xs, axis=axis),
    "unstack": lambda x, *, axis: list(np.moveaxis(x, axis, 0)),
    "split": _split,
    "pad": _pad,
    "slice": _slice,
    "rev": lambda x, *, dimensions: np.flip(x, dimensions).copy(),
    "iota": _iota,
    "cumsum": _cumulative(lambda a, b: a + b),
    "cumprod": _cumulative(lambda a, b: a * b),
    "cummax": _cumulative(_max),
    "cummin": _cumulative(_min),
    "reduce_sum": _reduce(lambda a, b: a + b),
    "reduce_max": _reduce(_max),
    "reduce_min": _reduce(_min),
    "reduce_prod": _reduce(lambda a, b: a * b),
    "reduce_or": _reduce(_or),
    "reduce_and": _reduce(_and),
    "sort": _sort,
    "copy": lambda x: x,
    "copy_p": lambda x: x,
    "cholesky": lambda x, **_: cholesky(x),
    "triangular_solve": lambda a, b, **kw: triangular_solve(
        a, b, **{k: kw[k] for k in ("left_side", "lower", "transpose_a", "unit_diagonal")}
    ),
}


class _LazyLU:
    """Stand-in for lu's outputs: only custom_linear_solve consumes them, and it solves in closed form."""


def evaluate(closed_jaxpr, *args) -> list[np.ndarray]:
    """Evaluate a ClosedJaxpr on object arrays of SymPy expressions; returns its outputs."""
    _solved().clear()
    try:
        return _eval_top(closed_jaxpr, args)
    finally:
        _solved().clear()


def _eval_top(closed_jaxpr, args):
    consts = [c if isinstance(c, np.ndarray) and c.dtype == object else constant(c) for c in closed_jaxpr.consts]
    return _eval(closed_jaxpr.jaxpr, consts, list(args))


def _eval(jaxpr, consts, args):
    env: dict = {}

    def read(v):
        if hasattr(v, "val"):  # Literal
            return constant(v.val)
        return env[v]

    for v, val in zip(jaxpr.constvars, consts, strict=True):
        env[v] = val if isinstance(val, np.ndarray) and val.dtype == object else constant(val)
    for v, val in zip(jaxpr.invars, args, strict=True):
        env[v] = val
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        ins = [read(v) for v in eqn.invars]
        params = dict(eqn.params)
        if name in ("jit", "pjit", "closed_call", "core_call", "remat", "checkpoint", "custom_vjp_call"):
            sub = params.get("jaxpr") or params.get("call_jaxpr") or params.get("fun_jaxpr")
            outs = _eval_closed(sub, ins)
        elif name == "custom_jvp_call":
            outs = _eval_closed(params["call_jaxpr"], ins)
        elif name == "lu":
            outs = [_LazyLU()] * len(eqn.outvars)
        elif name == "custom_linear_solve":
            outs = _linear_solve(params, ins)
        elif name in _INTEGER_RULES and np.issubdtype(eqn.outvars[0].aval.dtype, np.integer):
            rule = _INTEGER_RULES[name] or _reduce(_bitor if name == "reduce_or" else _bitand)
            res = rule(*ins, **params)
            outs = [res]
        elif name == "convert_element_type":
            res = _convert(*ins, **params, _src_kind=np.dtype(eqn.invars[0].aval.dtype).kind)
            outs = [res]
        elif name in RULES:
            res = RULES[name](*ins, **params)
            outs = res if eqn.primitive.multiple_results else [res]
        else:
            raise Unsupported(f"primitive {name!r} has no closed-form rule")
        for v, val in zip(eqn.outvars, outs, strict=True):
            if isinstance(val, _LazyLU):
                env[v] = val
            else:
                val = _obj(val)
                if tuple(val.shape) != tuple(v.aval.shape):
                    raise Unsupported(f"{name}: produced shape {val.shape}, expected {v.aval.shape}")
                env[v] = val
    return [read(v) for v in jaxpr.outvars]


def _eval_closed(sub, ins):
    if hasattr(sub, "jaxpr") and hasattr(sub, "consts"):
        return _eval(sub.jaxpr, list(sub.consts), ins)
    return _eval(sub, [], ins)


def _linear_solve(params, ins):
    """custom_linear_solve (jnp.linalg.solve): recover A from the matvec jaxpr, solve in closed form."""
    n_mv = params["const_lengths"].matvec
    total = sum(params["const_lengths"])
    mv_consts, b = ins[:n_mv], ins[total:]
    if len(b) != 1 or b[0].ndim != 1:
        raise Unsupported("custom_linear_solve with a structured right-hand side")
    b = b[0]
    n = b.shape[0]
    matvec = params["jaxprs"].matvec
    if any(isinstance(c, _LazyLU) for c in mv_consts):
        raise Unsupported("matvec depends on an LU factorization")
    cols = []
    for j in range(n):
        e = constant(np.eye(n)[j].astype(np.float64))
        (col,) = _eval(matvec.jaxpr, list(matvec.consts), [*mv_consts, e])
        cols.append(col)
    A = np.stack(cols, axis=1)
    x = solve(A, b)
    if (
        len(mv_consts) == 1
        and mv_consts[0].shape == A.shape
        and all(mv_consts[0][i, j] == A[i, j] for i in range(n) for j in range(n))
    ):
        _solved()[id(x)] = (mv_consts[0], b, x)  # matvec is "A @ v" with A this very array
    return [x]
