"""SymPy expressions -> the C block functions of :mod:`jaxmm.fastpath.c` (vector types over BLK rollouts).

The printing half of the C fast path, kept apart so that SymPy is imported only where a closed form is derived:
loading a cached closed form, building and calling its kernels (:mod:`jaxmm.fastpath.c`, :mod:`~.ffi`) need
none of it (SymPy's import is about 0.8 s of every process otherwise). See :mod:`jaxmm.fastpath.c` for what
the blocks are and how they are compiled.
"""

from __future__ import annotations

import re

import sympy as sp

from . import emit
from . import symbolic as S
from .c import LANES_PAY, block_function, ffi_handler

_CFUNCS = {
    sp.sin: "vsin", sp.cos: "vcos", sp.tan: "vtan", sp.exp: "vexp", sp.log: "vlog", sp.tanh: "vtanh",
    S.Abs: "vfabs", S.Sqrt: "vsqrt", S.Sign: "vsign", S.Floor: "vfloor", S.Acos: "vacos", S.Asin: "vasin",
    S.Atan: "vatan", S.Atan2: "vatan2", S.Fmod: "vfmod", S.Max: "vmax", S.Min: "vmin", S.BitOr: "vbitor",
    S.BitAnd: "vbitand",
}  # fmt: skip
_BOOL = (S.Lt, S.Le, S.Gt, S.Ge, S.Eq, S.Ne, S.And, S.Or, S.Not, S.IsFinite)


def is_bool(e) -> bool:
    """Whether an expression is a predicate (printed as a lane mask ``vl``) rather than a number (``vd``)."""
    if e is sp.true or e is sp.false or isinstance(e, _BOOL):
        return True
    return isinstance(e, S.Select) and is_bool(e.args[1])


class CPrinter(emit.Printer):
    """Prints SymPy expressions as C vector expressions over BLK rollouts (numbers ``vd``, predicates ``vl``)."""

    def __call__(self, e) -> str:
        if e in self.names:
            return self.names[e]
        if e is sp.true or e is sp.false:
            return "VL_TRUE" if e is sp.true else "VL_FALSE"
        if e.is_Number or isinstance(e, sp.NumberSymbol):
            text = emit._literal(e)
            return "VD(" + {"_m.nan": "NAN", "_m.inf": "INFINITY", "(-_m.inf)": "(-INFINITY)"}.get(text, text) + ")"
        func = type(e)
        if func in emit._CMP:
            a, b = e.args
            return f"({self(a)} {emit._CMP[func]} {self(b)})"
        if func is S.Select:
            c, a, b = e.args
            return f"{'vsel_l' if is_bool(a) else 'vsel'}({self(c)}, {self(a)}, {self(b)})"
        if func is S.And:
            return f"({self(e.args[0])} & {self(e.args[1])})"
        if func is S.Or:
            return f"({self(e.args[0])} | {self(e.args[1])})"
        if func is S.Not:
            return f"(~{self(e.args[0])})"
        if func is S.IsFinite:
            return f"visfinite({self(e.args[0])})"
        if func in _CFUNCS:
            return f"{_CFUNCS[func]}({', '.join(self(a) for a in e.args)})"
        if e.is_Add or e.is_Mul or e.is_Pow:
            return super().__call__(e)
        raise S.Unsupported(f"no C printer for {func.__name__}")

    def _ipow(self, b, n):
        return f"vpowi({b}, {n})"

    def _sqrt(self, b):
        return f"vsqrt({b})"

    def _power(self, b, e):
        return f"vpow({b}, {e})"


def _statements(pr, outputs, first_out: int, prefix: str) -> list[str]:
    """The temporaries (of :func:`jaxmm.fastpath.emit.schedule`, named ``{prefix}k``) and the stores
    ``out[first_out + k]`` of ``outputs``, printed by ``pr``."""
    decl = lambda e: "vl" if is_bool(e) else "vd"  # noqa: E731
    lines = [f"  const {decl(e)} {tmp} = {text};" for tmp, text, e in emit.schedule(outputs, pr, prefix)]
    return lines + [f"  out[{first_out + k}] = {pr(e)};" for k, e in enumerate(outputs)]


_OP = re.compile(r"[-+*/]|\bv\w+\(")


def _ops(lines) -> int:
    """Arithmetic operators and vector-function calls on the right of the statements (a cost proxy)."""
    return sum(len(_OP.findall(ln.partition("=")[2])) for ln in lines)


def pair_source(name: str, arg_syms: list, arg_names: list[str], outputs: list, n_first: int, in_shapes,
                out_shapes) -> str:  # fmt: skip
    """C source of a closed form's two block functions and their FFI handlers: ``{name}_all`` (every output) and
    ``{name}_first`` (the first ``n_first``: the first output leaf, ``out_shapes[0]``).

    Where the single-rollout path of kernels/steps.c.in pays (:func:`~.c.time_lanes_pay`) the two share one body,
    ``{name}_eval``: the first outputs, then ``if (!all) return;``, then the rest, printed from the inputs anew
    (temporaries ``u``: no value of the source lives across the return; the compiler merges what the two parts
    share). Why: that path takes RK4's stage 1 from the xdot-only call where a batch takes it from the
    all-outputs call, and two separately compiled blocks need not agree in the last bits (GCC reassociates and
    contracts an expression differently when other outputs share its parts: about a fifth of xdot's components
    differed in the dynamic loops); one body executes the same instructions up to the return. It costs the
    xdot-only call a few per cent (the values the rest shares stay live up to the return; an earlier form that
    reused the first part's temporaries after it was slower still) and saves stage 1 of one rollout much more
    (measured, BENCHMARKS.md). ``JM_ONE_BODY`` (prelude) stops GCC cloning ``{name}_eval`` per constant argument;
    :func:`~.c.build` compiles the result after the prelude.
    Elsewhere: two separate block functions. A comment records the operation counts
    time_lanes_pay weighs: the xdot-only block's and every output's as one block.
    """
    names = {s: n for s, n in zip(arg_syms, arg_names, strict=True)}
    head = _statements(CPrinter(dict(names)), outputs[:n_first], 0, "t")
    every = _statements(CPrinter(dict(names)), outputs, 0, "t")
    n_head, n_all = _ops(head), _ops(every)
    lines = [f"/* {name}: operations: first {n_head}, all {n_all} */"]
    if n_all > LANES_PAY * n_head:
        tail = _statements(CPrinter(dict(names)), outputs[n_first:], n_first, "u")
        body = [*head, "  if (!all) return;", *tail]
        lines += block_function(f"{name}_eval", arg_names, body, "const vd* in, vd* out, int all", attrs="JM_ONE_BODY ")
        lines.append(f"static void {name}_all_block(const vd* in, vd* out) {{ {name}_eval(in, out, 1); }}")
        lines.append(f"static void {name}_first_block(const vd* in, vd* out) {{ {name}_eval(in, out, 0); }}")
    else:
        lines += block_function(f"{name}_all_block", arg_names, every)
        lines += block_function(f"{name}_first_block", arg_names, head)
    return ("\n".join(lines) + "\n" + ffi_handler(f"{name}_all", len(arg_syms), len(outputs), in_shapes, out_shapes)
            + ffi_handler(f"{name}_first", len(arg_syms), n_first, in_shapes, out_shapes[:1]))  # fmt: skip
