"""SymPy expressions -> straight-line Python source over an array namespace.

The emitted function takes the namespace first (``_m``: see
:mod:`jaxmm.fastpath.namespaces`) and then one scalar argument per input
element; it returns one scalar per output element. Run on JAX values it
traces to a flat elementwise graph (so XLA fuses it into a few loops over
the batch); run on NumPy arrays of shape (batch,) it is a vectorised NumPy
right-hand side.
"""

from __future__ import annotations

import math

import sympy as sp

from . import symbolic as S

_FUNCS = {
    sp.sin: "sin", sp.cos: "cos", sp.tan: "tan", sp.exp: "exp", sp.log: "log", sp.tanh: "tanh",
    S.Abs: "abs", S.Sqrt: "sqrt", S.Sign: "sign", S.Floor: "floor", S.Acos: "arccos", S.Asin: "arcsin",
    S.Atan: "arctan", S.Atan2: "arctan2", S.Fmod: "fmod", S.Max: "maximum", S.Min: "minimum", S.Select: "where",
    S.And: "logical_and", S.Or: "logical_or", S.Not: "logical_not", S.IsFinite: "isfinite",
    S.BitOr: "bitor", S.BitAnd: "bitand",
}  # fmt: skip
_CMP = {S.Lt: "<", S.Le: "<=", S.Gt: ">", S.Ge: ">=", S.Eq: "==", S.Ne: "!="}


def _literal(e) -> str:
    if e is sp.true or e is sp.false:
        return str(bool(e is sp.true))
    v = float(e)
    if math.isnan(v):
        return "_m.nan"
    if math.isinf(v):
        return "_m.inf" if v > 0 else "(-_m.inf)"
    return repr(v)


class Printer:
    """Prints one expression, names for CSE temporaries and inputs given in ``names``."""

    def __init__(self, names: dict):
        self.names = names

    def __call__(self, e) -> str:
        if e in self.names:
            return self.names[e]
        if e.is_Number or e in (sp.true, sp.false) or isinstance(e, sp.NumberSymbol):
            return _literal(e)
        if e.is_Add:
            terms = [self(a) for a in e.args]
            out = terms[0]
            for t in terms[1:]:
                out += f" - {t[1:]}" if t.startswith("-") else f" + {t}"
            return f"({out})"
        if e.is_Mul:
            return self._mul(e)
        if e.is_Pow:
            return self._pow(*e.args)
        func = type(e)
        if func in _CMP:
            a, b = e.args
            return f"({self(a)} {_CMP[func]} {self(b)})"
        if func in _FUNCS:
            return f"_m.{_FUNCS[func]}({', '.join(self(a) for a in e.args)})"
        raise S.Unsupported(f"no printer for {func.__name__}")

    def _mul(self, e):
        coeff, factors = e.as_coeff_mul()
        num, den = [], []
        for f in factors:
            if f in self.names or not (f.is_Pow and f.args[1].is_Number and f.args[1] < 0):
                num.append(self(f))
            else:
                base, ex = f.args
                pos = base ** (-ex)
                den.append(self.names[pos] if pos in self.names else self._pow(base, -ex))
        sign = ""
        if coeff == -1:
            sign = "-"
        elif coeff != 1:
            num.insert(0, _literal(coeff))
        text = " * ".join(num) if num else "1.0"
        if den:
            text = f"{text} / ({' * '.join(den)})" if len(den) > 1 else f"{text} / {den[0]}"
        return f"{sign}({text})" if sign else f"({text})"

    def _pow(self, base, ex):
        b = self(base)
        if ex.is_Integer:
            n = int(ex)
            if n == 1:
                return b
            if n > 0:
                return f"({self._ipow(b, n)})"
            return f"(1.0 / {self._ipow(b, -n)})" if n != -1 else f"(1.0 / {b})"
        if ex.is_Rational and ex.q == 2:
            p = int(ex.p)
            root = self._sqrt(b)
            k = abs(p) // 2
            mag = root if k == 0 else f"({self._ipow(b, k)} * {root})" if k > 1 else f"({b} * {root})"
            return mag if p > 0 else f"(1.0 / {mag})"
        return self._power(b, self(ex))

    # The three spellings a printer for another language overrides (jaxmm.fastpath.c_print.CPrinter).
    def _ipow(self, b: str, n: int) -> str:  # b ** n for an integer n >= 2
        return f"{b} ** {n}"

    def _sqrt(self, b: str) -> str:
        return f"_m.sqrt({b})"

    def _power(self, b: str, e: str) -> str:
        return f"_m.power({b}, {e})"


def _use_counts(outputs) -> dict:
    """How often each compound subexpression is referenced, over the expression DAG (each node once)."""
    counts: dict = {}
    stack = list(outputs)
    while stack:
        e = stack.pop()
        if e.is_Atom:
            continue
        n = counts.get(e, 0)
        counts[e] = n + 1
        if n == 0:
            stack.extend(e.args)
    return counts


def schedule(outputs, pr, prefix: str = "t"):
    """Yield ``(name, text, expression)`` for each temporary (named ``{prefix}0``, ``{prefix}1``, ...), children
    before parents, and register it in ``pr.names``.

    Common subexpressions are found on SymPy's hash-consed expression DAG:
    every compound node referenced more than once becomes a temporary (and
    any whose text grows past 400 characters), the rest are written inline
    (sympy.cse's sub-product matching is not used: XLA's own CSE and fusion
    handle what is left, and it miscombined products of these expressions
    in sympy 1.14). ``pr`` is the printer (Python or C) whose text is yielded.
    """
    counts = _use_counts(outputs)
    # post-order over the DAG: children before parents, so temporaries are defined before use
    order, seen = [], set()
    stack = [(e, False) for e in reversed(outputs)]
    while stack:
        e, expanded = stack.pop()
        if e.is_Atom or e in seen:
            continue
        if expanded:
            seen.add(e)
            order.append(e)
        else:
            stack.append((e, True))
            stack.extend((a, False) for a in reversed(e.args))
    n_temps = 0
    for e in order:
        text = pr(e)
        if counts.get(e, 0) > 1 or len(text) > 400:
            tmp = f"{prefix}{n_temps}"
            n_temps += 1
            yield tmp, text, e
            pr.names[e] = tmp


def function_source(name: str, arg_names: list[str], arg_syms: list, outputs: list, doc: str = "") -> tuple[str, int]:
    """(Python source of ``def name(_m, *args)``, number of temporaries); temporaries as in :func:`schedule`."""
    pr = Printer({s: n for s, n in zip(arg_syms, arg_names, strict=True)})
    lines = [f"def {name}(_m, {', '.join(arg_names)}):"]
    if doc:
        lines.append(f'    """{doc}"""')
    temps = [f"    {tmp} = {text}" for tmp, text, _ in schedule(outputs, pr)]
    lines += temps
    lines.append("    return (")
    lines += [f"        {pr(e)}," for e in outputs]
    lines.append("    )")
    return "\n".join(lines) + "\n", len(temps)
