"""A system's closed loop as a :class:`~jaxmm.integrate.VectorField`, built before jit.

Two implementations of the same function ``f(x, (gains, plant, nominal, task)) ->
(xdot, StepInfo)``:

- the **reference** (:func:`reference_field`): :meth:`jaxmm.systems.base.System.rhs`,
  autodiff through the generic Lagrangian reduction, the controllers' Jacobians and
  linearised references. Slow (tens of microseconds per rollout-step) and the
  definition of the model;
- the **generated** closed form (:func:`generated_field`, the default everywhere):
  the reference's own jaxpr evaluated in SymPy, common subexpressions shared
  (:mod:`jaxmm.fastpath`), run as compiled C kernels called from XLA (backend "c":
  CPU, float64, a C compiler; each RK4 step is one fused kernel call) or as
  generated JAX code (backend "xla"). Nothing is typed by hand, so a new mechanism
  or controller gets its fast path by being traceable; agreement with the reference
  is tested to 1e-12 at random states and along rollouts (tests/test_fast.py).

Building a generated field derives its closed form (seconds, once per configuration
and machine: the sources are cached in ``Settings.closed_form_dir``) and compiles its
C kernels, here, outside any trace; what is traced later only calls them. A loop the
generator cannot express (a primitive without a symbolic rule, e.g. the grid search of
:class:`jaxmm.paths.ParametricCurve`'s projection) falls back to the reference with one
warning, and the field's ``kind`` says so.
"""

from __future__ import annotations

import threading
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from . import linalg
from . import summaries as _summ
from .choices import RHS
from .integrate import VectorField, rk4_step
from .runtime import Settings

RHS_CHOICES = RHS

_FORMS: dict = {}  # derivation key -> ClosedForm (one derivation per configuration and process)
_LOCK = threading.Lock()
_WARNED: set = set()


def reference_field(system, *, mode, coriolis, correction, exact_model) -> VectorField:
    """``system.rhs`` as a field. With ``exact_model`` the nominal parameters serve as the plant's too
    (the same pytree passed twice, so the plant's reduction is reused: see System.rhs)."""
    opts = dict(mode=mode, coriolis=coriolis, correction=correction)

    def fn(x, args):
        g, p, n, t = args
        return system.rhs(x, g, n if exact_model else p, n, t, **opts)

    return VectorField(fn=fn, kind="reference")


def _struct(tree):
    return jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(jnp.shape(a), jnp.result_type(a)), tree)


def closed_form_of(system, *, mode, coriolis, correction, exact_model, example, settings: Settings, log=None):
    """The ClosedForm of ``system.rhs`` for this configuration; ``example`` = (x, (gains, plant, nominal,
    task)) of one instance fixes structure, shapes and dtypes. With ``exact_model`` the plant argument is
    dropped (one model). ``log(message)`` hears about a derivation (seconds of work)."""
    from .fastpath import closed_form

    x, (gains, plant, nominal, task) = _struct(example)
    leaves, tree = jax.tree_util.tree_flatten((x, gains, plant, nominal, task))
    key = (system.name, mode, coriolis, correction, exact_model, tree, tuple((v.shape, v.dtype) for v in leaves),
           str(settings.closed_form_dir))  # fmt: skip
    opts = dict(mode=mode, coriolis=coriolis, correction=correction)
    tag = f"{system.name}_{mode}_{coriolis}{'' if correction else '_nock'}{'_exact' if exact_model else ''}"

    def on_derive(name):
        if log is not None:
            log(f"deriving the closed form of the {system.name} {mode} loop ({name}), once per configuration "
                f"and machine (seconds), cached in {settings.closed_form_dir}")  # fmt: skip

    with _LOCK:
        if key not in _FORMS:
            if exact_model:
                fn = lambda x, g, n, t: system.rhs(x, g, n, n, t, **opts)  # noqa: E731
                args = (x, gains, nominal, task)
            else:
                fn = lambda x, g, p, n, t: system.rhs(x, g, p, n, t, **opts)  # noqa: E731
                args = (x, gains, plant, nominal, task)
            # Traced with JAX's own linear-algebra primitives (jaxmm.linalg.lapack_primitives), which the symbolic
            # evaluator solves in closed form; the reference itself runs jaxmm.linalg's unrolled versions (XLA:CPU's
            # batched LAPACK calls can deadlock its thread pool).
            with linalg.lapack_primitives():
                _FORMS[key] = closed_form(fn, *args, name=tag, cache_dir=settings.closed_form_dir,
                                          on_derive=on_derive)  # fmt: skip
        return _FORMS[key]


def c_unavailable(dtype, settings: Settings) -> str | None:
    """Why the C kernels cannot run here for ``dtype`` (None if they can; probes the compiler once)."""
    from .fastpath import c

    if jax.default_backend() != "cpu":
        return f"the default JAX backend is {jax.default_backend()}, not cpu"
    if jnp.dtype(dtype) != jnp.float64:
        return "the C kernels are float64 only"
    return c.probe(settings.closed_form_dir, settings.cc)


def resolve_backend(backend: str, dtype, settings: Settings) -> str:
    """The generated field's backend that ``backend`` ("auto", "c" or "xla") means here: "c" or "xla".

    "auto": the C kernel where it runs (CPU, float64, a working C compiler), else XLA; a missing or
    broken compiler is warned about once. "c" where it cannot run raises ValueError naming why.
    """
    if backend not in ("auto", "c", "xla"):
        raise ValueError(f"backend must be 'auto', 'c' or 'xla', got {backend!r}")
    if backend == "xla":
        return "xla"
    why = c_unavailable(dtype, settings)
    if why is None:
        return "c"
    if backend == "c":
        raise ValueError(f"the C fast path cannot run here: {why}")
    if why not in _WARNED and "float64 only" not in why and "not cpu" not in why:  # expected: not worth a warning
        _WARNED.add(why)
        warnings.warn(f"jaxmm: generated right-hand side on XLA instead of the C kernel ({why})", stacklevel=3)
    return "xla"


def summary_update_form(n_x: int, info_struct, summary: tuple, settings: Settings):
    """The closed form of :func:`jaxmm.summaries.update` for ``summary`` = (SummaryConfig, singular_tol,
    frenet_tol): arguments (acc, step, x, info, dt, t_tail), outputs the accumulator (float64 values; int32
    ones held exactly). ``info_struct``: the StepInfo shapes of the loop's right-hand side."""
    from .fastpath import closed_form

    cfg, singular_tol, frenet_tol = summary
    f64 = jnp.float64
    acc = _struct(_summ.init(info_struct.tau.shape[0], f64))
    example = (acc, jax.ShapeDtypeStruct((), jnp.int32), jax.ShapeDtypeStruct((n_x,), f64), info_struct,
               jax.ShapeDtypeStruct((), f64), jax.ShapeDtypeStruct((), f64))  # fmt: skip

    def upd(acc, step, x, info, dt, t_tail):
        return _summ.update(acc, step, x, info, dt=dt, t_tail=t_tail, cfg=cfg, singular_tol=singular_tol,
                            frenet_tol=frenet_tol)  # fmt: skip

    leaves, tree = jax.tree_util.tree_flatten(example)
    key = ("summary_update", summary, tree, tuple((v.shape, v.dtype) for v in leaves), str(settings.closed_form_dir))
    with _LOCK:
        if key not in _FORMS:
            _FORMS[key] = closed_form(upd, *example, name=f"summary_update_x{n_x}_t{info_struct.tau.shape[0]}",
                                      cache_dir=settings.closed_form_dir)  # fmt: skip
        return _FORMS[key]


STEPS_ROWS = 64  # save intervals per multi-step kernel call when a trajectory is saved (one kernel variant)


def _steps_method(cf, kernels, summary, exact_model):
    """The multi-step field method (``VectorField.steps``) of the C closed form ``cf`` on ``kernels`` ({rows:
    StepsKernel}), for ``summary``: one kernel for one save interval per call (sweeps save only the end state)
    and one for up to STEPS_ROWS intervals (trajectories: XLA's per-call cost is then paid once per STEPS_ROWS
    save points). The accumulator travels packed (``steps.pack``/``steps.unpack``: one buffer through the loop)."""
    from .fastpath import namespaces

    cfg, singular_tol, frenet_tol = summary

    def reference(x, acc, step, form_args, dt, t_tail, n_int, n, m):
        """The same intervals in JAX (the generated JAX form, the summaries' own update): the kernel's JVP."""

        def one(carry, _):
            y, a, k = carry
            y_new, info = rk4_step(lambda z: cf(z, *form_args, ops=namespaces.FAST_JAX), y, dt)
            a = _summ.update(a, k, y, info, dt=dt, t_tail=t_tail, cfg=cfg, singular_tol=singular_tol,
                             frenet_tol=frenet_tol)  # fmt: skip
            return (y_new, a, k + 1), info.tau

        def interval(carry, j):
            y, a, k = carry
            (y_n, a_n, k_n), taus = jax.lax.scan(one, (y, a, k), None, length=n)
            keep = j < n_int
            new = jax.tree_util.tree_map(lambda u, v: jnp.where(keep, u, v), (y_n, a_n, k_n), (y, a, k))
            return new, (jnp.where(keep, y, 0.0), jnp.where(keep, taus[0], 0.0))

        (xe, ae, _), (xs, taus) = jax.lax.scan(interval, (x, acc, step), jnp.arange(m, dtype=jnp.int32))
        return xe, ae, xs, taus

    def steps(x, acc, step, args, dt, t_tail, n, n_intervals, m):
        g, p, nom, t = args
        form_args = (g, nom, t) if exact_model else (g, p, nom, t)
        ref = lambda *a: reference(*a, n, m)  # noqa: E731
        return kernels[m](x, acc, step, form_args, dt, t_tail, n, n_intervals, reference=ref)

    steps.rows = tuple(kernels)
    steps.kernels = kernels  # {rows: StepsKernel}
    any_kernel = next(iter(kernels.values()))  # every one shares the update form, so its packing
    steps.pack, steps.unpack = any_kernel.pack, any_kernel.unpack  # the accumulator as the kernels carry it
    return steps


def generated_field(system, *, mode, coriolis, correction, exact_model, example, backend="auto",
                    settings: Settings | None = None, log=None, ops=None, summary=None,
                    single: bool = False) -> VectorField:  # fmt: skip
    """The closed form of ``system.rhs`` as a field (see the module docstring); built now, called later.

    ``backend``: "c", "xla" or "auto" (:func:`resolve_backend`); ``ops``: the namespace of the XLA
    form (default: :data:`~jaxmm.fastpath.namespaces.FAST_JAX` on CPU, the native functions elsewhere).
    ``summary``: (SummaryConfig, singular_tol, frenet_tol) of the rollouts to come: with the C backend the
    field then also gets a multi-step kernel with those summaries folded in (``VectorField.steps``), from the
    library build tuned for a single rollout where ``single`` (the field of runs of a batch of 1), else for a batch
    (:func:`jaxmm.fastpath.ffi.build_with_steps`: the same bits either way; ``example``'s values are what the
    first build times). Where the loop has no closed form, warns and returns the reference field.
    """
    from .fastpath import Unsupported, c, namespaces
    from .fastpath.ffi import build_kernels, build_with_steps

    settings = settings or Settings()
    try:
        cf = closed_form_of(system, mode=mode, coriolis=coriolis, correction=correction, exact_model=exact_model,
                            example=example, settings=settings, log=log)  # fmt: skip
    except Unsupported as e:
        why = f"no closed form for this {system.name} loop ({e})"
        warnings.warn(f"jaxmm: {why}; using the autodiff reference", stacklevel=2)
        ref = reference_field(system, mode=mode, coriolis=coriolis, correction=correction, exact_model=exact_model)
        return VectorField(fn=ref.fn, kind=f"reference (fallback: {why})")

    # the closed form's arguments: an exact model was derived with one parameter pytree
    def unpack(x, args):
        g, p, n, t = args
        return (x, g, n, t) if exact_model else (x, g, p, n, t)

    dtype = jnp.result_type(example[0])
    if ops is None and resolve_backend(backend, dtype, settings) == "c":
        steps = None
        try:
            if summary is not None and cf.has_step:  # one library: the field's kernels and the multi-step ones
                info_struct = cf.out_struct[1]
                upd = summary_update_form(int(jnp.size(example[0])), info_struct, summary, settings)
                inputs = [np.ravel(np.asarray(v, np.float64)) for v in jax.tree_util.tree_leaves(unpack(*example))]
                kern, multi = build_with_steps(cf, upd, settings.closed_form_dir, settings.cc, (1, STEPS_ROWS),
                                               single=single, inputs=np.concatenate(inputs))  # fmt: skip
                steps = _steps_method(cf, multi, summary, exact_model)
            else:
                kern = build_kernels(cf, settings.closed_form_dir, settings.cc)
        except c.BuildError as e:
            raise RuntimeError(f"jaxmm: the C kernel of the {system.name} {mode} loop failed to build (use "
                               f"backend 'xla', or $JAXMM_FAST_BACKEND=xla on the CLI): {e}") from None  # fmt: skip

        def step(x, dt, args):
            # The JVP of the fused C step is that of the same RK4 step on the generated JAX form.
            ref = lambda dt_, x_, *rest: rk4_step(lambda y: cf(y, *rest, ops=namespaces.FAST_JAX), x_, dt_)  # noqa: E731
            return kern.step(dt, *unpack(x, args), reference=ref)

        return VectorField(fn=lambda x, args: kern(*unpack(x, args)), rate=lambda x, args: kern.first(*unpack(x, args)),
                           step=step if cf.has_step else None, kind="generated (c)", steps=steps,
                           steps_config=summary if steps is not None else None)  # fmt: skip
    if ops is None:
        ops = namespaces.FAST_JAX if jax.default_backend() == "cpu" else namespaces.JAX
    fn = lambda x, args: cf(*unpack(x, args), ops=ops)  # noqa: E731
    return VectorField(fn=fn, rate=lambda x, args: fn(x, args)[0], kind="generated (xla)")


def build_field(system, rhs: str, *, mode, coriolis, correction, exact_model, example, backend="auto",
                settings: Settings | None = None, log=None, summary=None,
                single: bool = False) -> VectorField:  # fmt: skip
    """``rhs`` = "generated" (default everywhere) or "reference": the field of :func:`generated_field` or
    :func:`reference_field` (``summary``, ``single``: see generated_field)."""
    if rhs == "reference":
        return reference_field(system, mode=mode, coriolis=coriolis, correction=correction, exact_model=exact_model)
    if rhs != "generated":
        raise ValueError(f"rhs must be one of {RHS_CHOICES}, got {rhs!r}")
    return generated_field(system, mode=mode, coriolis=coriolis, correction=correction, exact_model=exact_model,
                           example=example, backend=backend, settings=settings, log=log, summary=summary,
                           single=single)  # fmt: skip
