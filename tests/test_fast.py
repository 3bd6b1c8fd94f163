"""The generated closed form (the default right-hand side) against the autodiff reference (jaxmm.fastpath,
jaxmm.fields).

The reference is System.rhs itself (generic Lagrangian reduction, autodiff
Jacobians, LU solves); the generated field is derived from its jaxpr. They must
agree to 1e-12 at random states and along 1000-step rollouts, in every
system and mode, with an exact model and under model mismatch.
"""

import dataclasses
import json
import platform
import shutil
import subprocess

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import TOL
from helpers import random_states as _random_inputs
from helpers import rel as _rel

import jaxmm
from jaxmm import fastpath as codegen
from jaxmm import fields
from jaxmm.fastpath import c as C
from jaxmm.fastpath import namespaces
from jaxmm.fastpath import symbolic as S
from jaxmm.fastpath.ffi import build_kernels
from jaxmm.runtime import Settings

# The suite's one closed-form cache (the default, ~/.cache/jaxmm): each configuration is derived and its C kernels
# built once per machine, by whichever test needs it first (on CI's clean machine, from scratch). The forms are keyed
# on the traced function, so a code change derives anew; test_disk_cache_is_used_and_keyed_on_the_function checks
# that with a fresh directory. (A private cache here derived every configuration twice per run: minutes on 2 cores.)
SETTINGS = Settings()
HAVE_C = C.probe(SETTINGS.closed_form_dir) is None
needs_c = pytest.mark.skipif(not HAVE_C, reason=f"no working C compiler: {C.probe(SETTINGS.closed_form_dir)}")
BACKENDS = ["xla", pytest.param("c", marks=needs_c)]


def _field(S_, mode, example, backend="auto", exact=True, coriolis="christoffel"):
    x, (g, p, n, t) = example
    return fields.generated_field(S_, mode=mode, coriolis=coriolis, correction=True, exact_model=exact,
                                  example=example, backend=backend, settings=SETTINGS)  # fmt: skip


def _form(S_, mode, example, exact=True):
    return fields.closed_form_of(S_, mode=mode, coriolis="christoffel", correction=True, exact_model=exact,
                                 example=example, settings=SETTINGS)  # fmt: skip


CONFIGS = [("nhnh", "dynamic"), ("nhnh", "kinematic"), ("nhh", "dynamic"), ("nhh", "kinematic")]


# XLA compiling a dynamic loop's closed form takes 20-45 s: those two run with -m slow (C, the CPU default, and the
# kinematic loops on XLA run by default).
@pytest.mark.parametrize(
    "name,mode,backend",
    [pytest.param(n, m, b, marks=[pytest.mark.slow] if (m, b) == ("dynamic", "xla") else [needs_c] if b == "c" else [])
     for n, m in CONFIGS for b in ("xla", "c")],
)  # fmt: skip
def test_rhs_matches_reference_at_random_states(name, mode, backend):
    S_ = jaxmm.get_system(name)
    g, p, task = S_.paper_gains(), S_.Params(), S_.paper_task()
    g = dataclasses.replace(g, k2=0.7, K1=13.0)  # not the paper's numbers: no special values
    # Jitted: the reference vmapped op by op takes 20+ s to dispatch (3-4 s compiled).
    # xla runs on FAST_JAX (jaxmm.fastmath's sin/cos/atan2), the namespace used on CPU; the plain-jnp and
    # NumPy namespaces run the same source (test_numpy_namespace..., test_closed_form_of_small_functions...).
    fast = _field(S_, mode, (S_.paper_state(), (g, p, p, task)), backend)
    assert fast.kind == f"generated ({backend})"
    xs = _random_inputs(S_, 61, seed=sum(map(ord, name + mode)))  # 61: not a whole number of C blocks
    ref = jax.jit(jax.vmap(lambda x: S_.rhs(x, g, p, p, task, mode=mode)))(xs)
    got = jax.jit(jax.vmap(lambda x: fast(x, (g, p, p, task))))(xs)
    errs = jax.tree_util.tree_map(_rel, ref, got)
    assert max(jax.tree_util.tree_leaves(errs)) < TOL, errs
    # the xdot-only variant (RK4's stages 2-4; with C a kernel of its own, whose FMA contractions may differ)
    assert _rel(jax.jit(jax.vmap(lambda x: fast.rate(x, (g, p, p, task))))(xs), got[0]) < 1e-13  # both jitted


@pytest.mark.parametrize("backend", [pytest.param("xla", marks=pytest.mark.slow), pytest.param("c", marks=needs_c)])
def test_rhs_matches_reference_under_model_mismatch(backend):
    """Plant and controller with different parameters: the closed form keeps both pytrees apart."""
    S_ = jaxmm.NHNH
    g, task = S_.paper_gains(), S_.paper_task()
    nominal = S_.Params()
    plant = dataclasses.replace(nominal, m_p=13.0, I_w=0.08, a2=0.12)
    fast = _field(S_, "dynamic", (S_.paper_state(), (g, plant, nominal, task)), backend, exact=False)
    xs = _random_inputs(S_, 32, seed=3)
    ref = jax.jit(jax.vmap(lambda x: S_.rhs(x, g, plant, nominal, task)))(xs)
    got = jax.jit(jax.vmap(lambda x: fast(x, (g, plant, nominal, task))))(xs)
    assert max(jax.tree_util.tree_leaves(jax.tree_util.tree_map(_rel, ref, got))) < TOL
    # ... and it does read the plant: the exact-model closed form gives a different answer here
    exact = _field(S_, "dynamic", (S_.paper_state(), (g, nominal, nominal, task)), backend)
    wrong = jax.jit(jax.vmap(lambda x: exact(x, (g, plant, nominal, task))))(xs)
    assert _rel(ref[0], wrong[0]) > 1e-3


# Each case compiles the reference (and XLA's closed form, ~30 s): the most involved loop on the default backend
# runs by default, the rest with -m slow.
@pytest.mark.parametrize(
    "name,mode,backend",
    [(*CONFIGS[0], "auto"), *(pytest.param(*c, "auto", marks=pytest.mark.slow) for c in CONFIGS[1:]),
     *(pytest.param(*c, "xla", marks=pytest.mark.slow) for c in CONFIGS[:1])],
)  # fmt: skip
def test_rollout_matches_reference_over_1000_steps(name, mode, backend):
    S_ = jaxmm.get_system(name)
    x0 = np.asarray(S_.paper_state()) + np.random.default_rng(7).normal(0, 0.05, (2, S_.n_x))
    kw = dict(t_final=1.0, dt=1e-3, mode=mode, save_dt=0.1)
    ref = jaxmm.Simulator(name, rhs="reference", **kw).run(x0=x0)
    sim = jaxmm.Simulator(name, backend=backend, settings=SETTINGS, **kw)
    fast = sim.run(x0=x0)
    assert sim.rhs_kind in ("generated (c)", "generated (xla)") and fast.field_kind == sim.rhs_kind
    assert ref.field_kind == "reference"
    assert ref.state.shape == fast.state.shape == (2, 11, S_.n_x)
    assert _rel(ref.state, fast.state) < TOL
    assert _rel(ref.tau, fast.tau) < TOL
    for key in ("final_error", "peak_error", "max_lam_dt", "outcome"):
        np.testing.assert_allclose(fast.summary[key], ref.summary[key], rtol=1e-11, atol=1e-12)


@pytest.mark.slow
def test_numpy_namespace_is_a_vectorised_numpy_rhs():
    """The same generated source on NumPy arrays (batch, ) per scalar: equals the JAX closed form."""
    S_ = jaxmm.NHNH
    g, p, task = S_.paper_gains(), S_.Params(), S_.paper_task()
    cf = _form(S_, "dynamic", (S_.paper_state(), (g, p, p, task)))
    xs = np.asarray(_random_inputs(S_, 16, seed=5))
    xdot_np, info_np = cf(xs, g, p, task, ops=namespaces.NUMPY)
    assert isinstance(xdot_np, np.ndarray) and xdot_np.shape == (16, S_.n_x)
    xdot_ref, info_ref = jax.jit(jax.vmap(lambda x: S_.rhs(x, g, p, p, task)))(jnp.asarray(xs))
    assert _rel(xdot_ref, xdot_np) < TOL
    assert _rel(info_ref.stiffness, info_np.stiffness) < TOL
    # one unbatched state (the per-rollout NumPy rhs a scipy loop calls): scalar outputs stay 0-d
    xdot1, info1 = cf(xs[0], g, p, task, ops=namespaces.NUMPY)
    assert xdot1.shape == (S_.n_x,) and info1.lyapunov.shape == ()
    np.testing.assert_allclose(xdot1, xdot_np[0], rtol=1e-14, atol=1e-14)


def test_unsupported_primitive_falls_back_to_the_reference_with_a_warning():
    """A ParametricCurve path projects by a grid search (argmin): no closed form, so the autodiff path runs."""
    S_ = jaxmm.NHNH
    g, p = S_.paper_gains(), S_.Params()
    task = dataclasses.replace(S_.paper_task(), platform_path=jaxmm.paths.ParametricCurve(
        fn=lambda s: jnp.stack([s, 0.7 + 0.0 * s]), lo=-5.0, hi=5.0))  # fmt: skip
    with pytest.raises(codegen.Unsupported):
        _form(S_, "kinematic", (S_.paper_state(), (g, p, p, task)))
    with pytest.warns(UserWarning, match="no closed form"):
        f = _field(S_, "kinematic", (S_.paper_state(), (g, p, p, task)))
    assert f.kind.startswith("reference (fallback: no closed form")
    x = S_.paper_state()
    np.testing.assert_array_equal(f(x, (g, p, p, task))[0], S_.rhs(x, g, p, p, task, mode="kinematic")[0])
    # the Simulator falls back the same way, and says so in its result
    with pytest.warns(UserWarning, match="no closed form"):
        res = jaxmm.Simulator("nhnh", t_final=0.02, dt=0.01, mode="kinematic", settings=SETTINGS).run(task=task)
    assert res.field_kind.startswith("reference (fallback")


# --- the code generator on small functions -----------------------------------------------------------------


def test_closed_form_of_small_functions_matches_jax():
    def fn(a, M, b):
        w = jnp.where(a[0] > 0.3, jnp.sin(a[1]) ** 2, jnp.cos(a[2]))
        m = jnp.mod(a[0] - 3.0, 2 * jnp.pi)  # lax.rem + select: C fmod vs Python mod
        return jnp.linalg.solve(M, b) * w + jnp.arctan2(a[1], a[2]) + m, jnp.cumsum(a)[::-1] @ M

    rng = np.random.default_rng(0)
    args = (jnp.asarray(rng.normal(size=3)), jnp.asarray(rng.normal(size=(3, 3))), jnp.asarray(rng.normal(size=3)))
    cf = codegen.closed_form(fn, *args, name="small")
    for seed in range(5):
        r = np.random.default_rng(seed)
        a = (jnp.asarray(r.normal(size=3) * 4), jnp.asarray(r.normal(size=(3, 3))), jnp.asarray(r.normal(size=3)))
        for got, want in zip(cf(*a), fn(*a), strict=True):
            np.testing.assert_allclose(got, want, rtol=1e-11, atol=1e-12)


@pytest.mark.parametrize("n,blocks", [(3, None), (4, None), (5, [(0, 1), (2, 3, 4)])])
def test_symbolic_solve_against_numpy(n, blocks):
    """Cramer (n <= 3 blocks) and unpivoted elimination (SPD, n > 3) against LAPACK."""
    rng = np.random.default_rng(n)
    R = rng.normal(size=(n, n))
    A = R @ R.T + n * np.eye(n) if blocks is None or n == 4 else R
    if blocks:
        mask = np.zeros((n, n), bool)
        for b in blocks:
            mask[np.ix_(b, b)] = True
        A = np.where(mask, A, 0.0)
    b = rng.normal(size=n)
    x = S.solve(S.constant(A), S.constant(b))
    np.testing.assert_allclose(np.asarray(x, float), np.linalg.solve(A, b), rtol=1e-12)


def test_A_times_solve_folds_to_b():
    """The computed torque fed back through B* tau is folded exactly, not multiplied out."""
    A, b = jnp.eye(3) + 0.1, jnp.ones(3)
    cf = codegen.closed_form(lambda A, b: A @ jnp.linalg.solve(A, b), A, b, name="fold")
    assert cf.n_temporaries == 0 and " / " not in cf.source
    np.testing.assert_array_equal(cf(A, b), b)


def test_unknown_primitive_is_reported():
    with pytest.raises(codegen.Unsupported, match="while"):
        codegen.closed_form(lambda x: jax.lax.while_loop(lambda v: v < 1.0, lambda v: v * 2.0, x), jnp.array(0.1))


def test_disk_cache_is_used_and_keyed_on_the_function(tmp_path):
    derived = []
    f1 = codegen.closed_form(lambda x: jnp.sin(x) * 2.0, jnp.array(0.3), name="c", cache_dir=tmp_path,
                             on_derive=derived.append)  # fmt: skip
    files = list(tmp_path.glob("c_*.py"))
    assert len(files) == 1 and files[0].read_text() == f1.source and derived == ["c"]
    f2 = codegen.closed_form(lambda x: jnp.sin(x) * 2.0, jnp.array(0.3), name="c", cache_dir=tmp_path,
                             on_derive=derived.append)  # fmt: skip
    assert f2.source == f1.source and len(list(tmp_path.glob("c_*.py"))) == 1 and derived == ["c"]  # read, not derived
    codegen.closed_form(lambda x: jnp.sin(x) * 3.0, jnp.array(0.3), name="c", cache_dir=tmp_path)  # another function
    assert len(list(tmp_path.glob("c_*.py"))) == 2


def test_a_cached_closed_form_loads_and_runs_without_sympy():
    """SymPy is for deriving (0.8 s of every process's start otherwise): a process that finds the loop's closed
    form in the cache builds its field (C kernels where a compiler works) and runs without importing it."""
    import subprocess
    import sys

    jaxmm.Simulator("nhh", t_final=0.005, dt=1e-3, mode="kinematic", settings=SETTINGS).run()  # cached now
    code = (
        "import sys, jax; jax.config.update('jax_enable_x64', True); import jaxmm; "
        f"s = jaxmm.Simulator('nhh', t_final=0.005, dt=1e-3, mode='kinematic', "
        f"settings=jaxmm.Settings(cache_dir={str(SETTINGS.cache_dir)!r})); r = s.run(); "
        "print(r.field_kind); sys.exit(3 if 'sympy' in sys.modules else 0)"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"rc {proc.returncode} (3: SymPy was imported): {proc.stderr[-2000:]}"
    assert "deriving" not in proc.stderr and proc.stdout.strip() == ("generated (c)" if HAVE_C else "generated (xla)")


# --- the C kernels (jaxmm.codegen.c) ------------------------------------------------------------------------


def _nhnh_dynamic():
    S_ = jaxmm.NHNH
    g, p, task = S_.paper_gains(), S_.Params(), S_.paper_task()
    cf = _form(S_, "dynamic", (S_.paper_state(), (g, p, p, task)))
    return S_, cf, build_kernels(cf, SETTINGS.closed_form_dir), g, p, task


@needs_c
def test_c_kernel_batch_layouts_equal_one_rollout_at_a_time():
    """Batched == a loop of single calls, bit for bit: no batch axis, one, two (vmap of vmap, an argument
    batched on the outer axis only), and batches that do not fill the last block (1, 5)."""
    S_, cf, kern, g, p, task = _nhnh_dynamic()
    xs = _random_inputs(S_, 6, seed=11)
    single = [kern(x, g, p, task) for x in xs]
    for n in (1, 5, 6):
        batched = jax.jit(jax.vmap(lambda x: kern(x, g, p, task)))(xs[:n])
        for i in range(n):
            for a, b in zip(jax.tree_util.tree_leaves(batched), jax.tree_util.tree_leaves(single[i]), strict=True):
                np.testing.assert_array_equal(a[i], b)
    # two batch axes: states (2, 3), the gains batched over the outer axis only
    gs = jaxmm.stack([g, dataclasses.replace(g, K2=40.0)])
    two = jax.vmap(lambda gg, x3: jax.vmap(lambda x: kern(x, gg, p, task))(x3))(gs, xs.reshape(2, 3, -1))
    for i in range(2):
        gi = jax.tree_util.tree_map(lambda a, i=i: a[i], gs)
        for j in range(3):
            want = kern(xs[3 * i + j], gi, p, task)
            np.testing.assert_array_equal(two[0][i, j], want[0])
            np.testing.assert_array_equal(two[1].tau[i, j], want[1].tau)


@needs_c
@pytest.mark.parametrize(
    "name,mode", [("nhh", "dynamic"), ("nhh", "kinematic"), pytest.param("nhnh", "dynamic", marks=pytest.mark.slow)]
)
def test_c_xdot_only_block_is_the_all_outputs_blocks_xdot_bit_for_bit(name, mode):
    """Where the single-rollout path is compiled in (jaxmm.fastpath.c.time_lanes_pay), its stage 1 comes from the
    xdot-only block and a batch's from the all-outputs block: they share one body (c_print.pair_source), so xdot agrees
    in every bit at any state. Compiled as two functions they did not: 10 348 of 53 248 components differed in
    the last bits for (nh,h) dynamic (benchmarks/kernel_cost.py, BENCHMARKS.md)."""
    S_ = jaxmm.get_system(name)
    g, p, task = S_.paper_gains(), S_.Params(), S_.paper_task()
    cf = _form(S_, mode, (S_.paper_state(), (g, p, p, task)))
    assert C.time_lanes_pay(cf.c_source, cf.name)
    kern = build_kernels(cf, SETTINGS.closed_form_dir)
    xs = np.asarray(S_.paper_state()) + np.random.default_rng(9).uniform(-0.5, 0.5, (512, S_.n_x))
    every = jax.jit(jax.vmap(lambda x: kern(x, g, p, task)[0]))(xs)
    alone = jax.jit(jax.vmap(lambda x: kern.first(x, g, p, task)))(xs)
    np.testing.assert_array_equal(alone, every)


@needs_c
@pytest.mark.slow
def test_c_kernel_derivatives_are_those_of_the_closed_form():
    S_, cf, kern, g, p, task = _nhnh_dynamic()
    x = _random_inputs(S_, 1, seed=2)[0]
    jx = lambda x: cf(x, g, p, task, ops=namespaces.FAST_JAX)[0]  # noqa: E731
    jc = lambda x: kern.first(x, g, p, task)  # noqa: E731
    np.testing.assert_allclose(jax.jacfwd(jc)(x), jax.jacfwd(jx)(x), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(jax.grad(lambda x: jc(x).sum())(x), jax.grad(lambda x: jx(x).sum())(x),
                               rtol=1e-12, atol=1e-12)  # fmt: skip


@needs_c
@pytest.mark.parametrize("name", ["nhnh", "nhh"])
def test_fused_c_step_is_the_rk4_step_of_its_stages(name):
    """field.step (one C call per RK4 step) == jaxmm.integrate.rk4_step on the C stage kernels, at random
    states, for batches that do not fill a block, with one dt and with a dt per rollout (its derivatives: the
    next test)."""
    from jaxmm.integrate import rk4_step

    S_ = jaxmm.get_system(name)
    g, p, task = S_.paper_gains(), S_.Params(), S_.paper_task()
    args = (g, p, p, task)
    rhs = _field(S_, "dynamic", (S_.paper_state(), args), "c")
    assert rhs.step is not None
    xs = _random_inputs(S_, 5, seed=3)
    dts = jnp.array([1e-3, 2e-3, 5e-4, 1e-3, 3e-3])
    staged = lambda x, dt: rk4_step(lambda y: rhs(y, args), x, dt, lambda y: rhs.rate(y, args))  # noqa: E731
    fused = jax.jit(jax.vmap(lambda x, dt: rhs.step(x, dt, args)))
    want = jax.jit(jax.vmap(staged))(xs, dts)
    for got in (fused(xs, dts), jax.vmap(lambda x, dt: rhs.step(x, dt, args))(xs[:3], dts[:3])):
        n = len(got[0])
        for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want), strict=True):
            assert _rel(a, b[:n]) < 1e-14
    one_dt = jax.jit(jax.vmap(lambda x: rhs.step(x, 2e-3, args)))(xs)  # dt unbatched (stride 0)
    np.testing.assert_array_equal(one_dt[0][1], fused(xs, dts)[0][1])


@needs_c
@pytest.mark.slow  # compiles jacfwd and grad of both steps (about a minute on 2 cores)
@pytest.mark.parametrize("name", ["nhnh", "nhh"])
def test_fused_c_step_derivatives_are_those_of_the_jax_rk4_step(name):
    """The fused step's JVP (its custom_jvp rule) is that of the RK4 step of the JAX closed form."""
    from jaxmm.integrate import rk4_step

    S_ = jaxmm.get_system(name)
    g, p, task = S_.paper_gains(), S_.Params(), S_.paper_task()
    args = (g, p, p, task)
    rhs = _field(S_, "dynamic", (S_.paper_state(), args), "c")
    x = _random_inputs(S_, 5, seed=3)[0]
    cf = _form(S_, "dynamic", (x, args))
    jx = lambda x: rk4_step(lambda y: cf(y, g, p, task, ops=namespaces.FAST_JAX), x, 1e-3)[0]  # noqa: E731
    jc = lambda x: rhs.step(x, 1e-3, args)[0]  # noqa: E731
    np.testing.assert_allclose(jax.jacfwd(jc)(x), jax.jacfwd(jx)(x), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(jax.grad(lambda x: jc(x).sum())(x), jax.grad(lambda x: jx(x).sum())(x),
                               rtol=1e-12, atol=1e-12)  # fmt: skip


@needs_c
def test_c_kernel_rejects_wrong_buffers():
    """The handler checks what XLA hands it (a call built by hand with a wrong shape)."""
    S_, cf, kern, g, p, task = _nhnh_dynamic()
    target = kern.targets["first"]
    leaves = [jnp.asarray(v, jnp.float64) for v in jax.tree_util.tree_leaves((S_.paper_state(), g, p, task))]
    leaves[0] = jnp.zeros(10)  # a state of the wrong length
    call = jax.ffi.ffi_call(target, jax.ShapeDtypeStruct((S_.n_x,), jnp.float64))
    with pytest.raises(Exception, match="traced shape"):
        jax.block_until_ready(call(*leaves))


def test_backend_choice_and_a_missing_compiler(tmp_path):
    """No working compiler: auto warns once and runs XLA; "c" is refused with the reason; bad names are named."""
    with pytest.raises(jaxmm.InputError, match="JAXMM_FAST_BACKEND"):
        Settings.from_env({"JAXMM_FAST_BACKEND": "fastest"})
    assert Settings.from_env({"JAXMM_FAST_BACKEND": "xla"}).backend == "xla"
    assert fields.resolve_backend("xla", jnp.float64, SETTINGS) == "xla"
    assert fields.resolve_backend("auto", jnp.float32, SETTINGS) == "xla"  # float64 only, silently
    with pytest.raises(ValueError, match="float64 only"):
        fields.resolve_backend("c", jnp.float32, SETTINGS)
    with pytest.raises(jaxmm.InputError, match="backend must be"):
        jaxmm.Simulator("nhh", t_final=0.1, dt=0.01, backend="gpu")
    with pytest.raises(jaxmm.InputError, match="rhs must be"):
        jaxmm.Simulator("nhh", t_final=0.1, dt=0.01, rhs="fast")
    broken = Settings(cache_dir=tmp_path, cc="false")  # a "compiler" that always fails
    with pytest.warns(UserWarning, match="instead of the C kernel"):
        assert fields.resolve_backend("auto", jnp.float64, broken) == "xla"
    with pytest.raises(ValueError, match="failed"):
        fields.resolve_backend("c", jnp.float64, broken)
    sim = jaxmm.Simulator("nhh", t_final=0.1, dt=0.01, settings=broken)  # warned once already: silent now
    assert sim.rhs_kind == "generated (xla)"


@needs_c
def test_gradient_through_the_c_field_under_vmap_and_scan_equals_the_xla_form():
    """Reverse mode through scanned, checkpointed, vmapped C kernels (what tuning does) is that of the XLA form.

    (A jvp rule returning the JAX form's primal once broke this: a shape error under vmap + scan.)
    """
    from jaxmm.scenarios import set_gains

    S_ = jaxmm.NHH
    g, p, task = S_.paper_gains(), S_.Params(), S_.paper_task()
    xs = _random_inputs(S_, 3, seed=4)

    def objective(field):
        def J(k3, x):
            gg = set_gains(g, ["gains.k3"], [k3])

            @jax.checkpoint
            def step(c, _):
                xdot, info = field(c, (gg, p, p, task))
                return c + 0.01 * xdot, jnp.sum(jnp.array([1.0, 0.5]) * info.errors**2)

            return jax.lax.scan(step, x, None, length=4)[1].sum()

        return jax.jit(jax.value_and_grad(lambda k: jax.vmap(J, in_axes=(None, 0))(k, xs).sum()))(1.3)

    c_val, c_grad = objective(_field(S_, "kinematic", (S_.paper_state(), (g, p, p, task)), "c"))
    x_val, x_grad = objective(_field(S_, "kinematic", (S_.paper_state(), (g, p, p, task)), "xla"))
    assert _rel(c_val, x_val) < 1e-13 and _rel(c_grad, x_grad) < 1e-12 and abs(float(c_grad)) > 1e-3


@needs_c
def test_lane_width_is_chosen_by_timing_where_the_cpu_offers_several(tmp_path, monkeypatch):
    """With two candidate widths (as on AVX-512 or 128-bit SIMD), the kernel is timed at each once per CPU and
    kernel, the choice remembered; kernels built at the chosen width give the same numbers."""
    f = lambda x: (jnp.sin(x) * x + jnp.sqrt(x * x + 1.0),)  # noqa: E731
    form = codegen.closed_form(f, jnp.zeros(3), name="lanes_probe")
    monkeypatch.setattr(C, "lane_widths", lambda flags=None: (2, 4))
    from jaxmm.fastpath.ffi import lanes_for

    w = lanes_for(form, tmp_path)
    assert w in (2, 4)
    memo = json.loads((tmp_path / "lanes.json").read_text())
    assert list(memo.values()) == [w]
    monkeypatch.setattr(C, "build", lambda *a, **k: pytest.fail("timed again"))
    assert lanes_for(form, tmp_path) == w  # remembered, not rebuilt
    monkeypatch.undo()
    x = jnp.asarray(np.random.default_rng(0).normal(size=(7, 3)))
    got = jax.vmap(build_kernels(form, tmp_path))(x)
    np.testing.assert_allclose(got[0], f(x)[0], rtol=1e-14, atol=1e-15)
    assert C.lane_widths("flags : fpu sse2 avx2") == (4,) and C.lane_widths("Features : neon") == (2, 4)


def test_a_flag_set_is_kept_only_when_clearly_faster():
    """pick_build: the fastest candidate's lane width, with its flags unless they beat that width's _FLAGS alone by
    less than FLAGS_MARGIN; a path whose calls advance one rollout per lane compared per rollout."""
    m = C.FLAGS_MARGIN
    one = [(4, ()), (4, ("-fa",))]
    assert C.pick_build([1.0, 0.5 * (1.0 + m)], one) == 0  # faster, inside the margin: noise must not flip a memo
    assert C.pick_build([1.0, 0.99 * m], one) == 1
    assert C.pick_build([1.0, 1.3], one) == 0
    assert C.pick_build([1.0, 0.95 * m, 0.9 * m], [*one, (4, ("-fb",))]) == 2
    two = [*one, (8, ()), (8, ("-fa",))]
    # an 8-lane call taking 1.5x a 4-lane one: slower for one rollout, faster per rollout of a batch; its flags
    # kept only past the margin against the 8-lane plain build, not against the 4-lane one
    t = [1.0, 1.0, 1.5, 1.5 * (1.0 + m) / 2]
    assert C.pick_build(t, two) == 0 and C.pick_build(t, two, per_rollout=True) == 2
    assert C.pick_build([1.0, 1.0, 1.5, 1.5 * 0.99 * m], two, per_rollout=True) == 3


@needs_c
def test_compiler_flags_are_chosen_by_timing_and_remembered(tmp_path, monkeypatch):
    """A closed form with a fused step: every flag candidate built and its chain timed once per CPU, compiler and
    source, the choice and the times remembered in flags.json; the next build reads it (no timing); a candidate
    the compiler rejects leaves _FLAGS alone; the kernels give the function's numbers whichever was kept."""
    f = lambda x: (jnp.sin(x) * x[::-1] - jnp.sqrt(x * x + 1.0),)  # noqa: E731  (a rate of x: a fused step)
    form = codegen.closed_form(f, jnp.zeros(3), name="flags_probe")
    assert form.has_step
    kern = build_kernels(form, tmp_path)
    memo = json.loads((tmp_path / "flags.json").read_text())
    (entry,) = memo.values()
    assert tuple(entry["extra"]["chain"]) == kern.flags and kern.flags in C.FLAG_CANDIDATES
    assert len(entry["us"]["chain"]) == len(C.FLAG_CANDIDATES) and min(entry["us"]["chain"]) > 0
    candidates = [(w, tuple(e)) for w, e in entry["candidates"]]  # one width: the chain does not judge widths
    assert {w for w, _ in candidates} == {kern.lanes} == {entry["lanes"]["chain"]}
    assert (kern.lanes, kern.flags) == candidates[C.pick_build(entry["us"]["chain"], candidates)]
    monkeypatch.setattr(C, "pick_build", lambda *a, **k: pytest.fail("timed again"))
    assert build_kernels(form, tmp_path).flags == kern.flags
    monkeypatch.undo()
    monkeypatch.setattr(C, "FLAG_CANDIDATES", ((), ("-fno-such-option-jaxmm",)))
    other = tmp_path / "rejected"
    assert build_kernels(form, other).flags == () and not (other / "flags.json").exists()
    monkeypatch.setattr(C, "FLAG_CANDIDATES", ((), ("-fschedule-insns",)))
    monkeypatch.setattr(C, "is_gcc", lambda cc: False)  # another compiler: the plain flags, nothing timed
    monkeypatch.setattr(C, "pick_build", lambda *a, **k: pytest.fail("timed for a compiler not GCC"))
    assert build_kernels(form, tmp_path / "not_gcc").flags == ()
    monkeypatch.undo()
    version = subprocess.run([*C.compiler(SETTINGS.cc).split(), "--version"], capture_output=True, text=True).stdout
    assert C.is_gcc(SETTINGS.cc) is ("Free Software Foundation" in version)  # GCC's banner, not clang's
    x = jnp.asarray(np.random.default_rng(0).normal(size=(7, 3)))
    np.testing.assert_allclose(jax.vmap(kern)(x)[0], jax.vmap(f)(x)[0], rtol=1e-14, atol=1e-15)


def _sim_in(cache, **kw):
    """A Simulator of the (nh,h) kinematic loop on the cache directory ``cache``, which gets the suite's derived
    closed forms (their .py and .c: nothing derived again) but none of its libraries or timing memos."""
    forms = cache / "closed_form"
    forms.mkdir(parents=True, exist_ok=True)
    for f in [*SETTINGS.closed_form_dir.glob("*.py"), *SETTINGS.closed_form_dir.glob("*.c")]:
        shutil.copy(f, forms / f.name)
    return jaxmm.Simulator("nhh", mode="kinematic", t_final=0.05, dt=1e-3, save_dt=1e-2,
                           settings=Settings(cache_dir=cache), **kw)  # fmt: skip


@needs_c
def test_a_multi_step_library_is_tuned_per_path(tmp_path, monkeypatch):
    """A closed loop's library with its multi-step kernels is timed as a single rollout runs it and as a batch does
    (c.steps_bench's two entries, on the rollout's inputs) at each lane width the CPU offers: each path keeps its
    own candidate, remembered in flags.json with the times; a later build reads it (no timing). Made to pick
    differently (other flags and another width: 4 and 8 lanes offered), a single rollout and a batch load
    different builds of the same source where those compute the same bits, and the one rollout still equals its
    row of the batch bit for bit; a build whose bits differ (made to, here) is not picked for one rollout."""
    if not C.is_gcc(SETTINGS.cc):
        pytest.skip("the candidates are GCC's flags (another compiler builds the plain ones only)")
    x0 = np.asarray(jaxmm.NHH.paper_state()) + np.random.default_rng(3).normal(0.0, 0.05, (3, jaxmm.NHH.n_x))
    _sim_in(tmp_path / "timed").run(x0=x0[0])
    memo = json.loads((tmp_path / "timed" / "closed_form" / "flags.json").read_text())
    (entry,) = [v for k, v in memo.items() if "summary_update" in k]
    assert set(entry["extra"]) == set(entry["lanes"]) == set(entry["us"]) == set(C.STEPS_BENCH_PATHS)
    candidates = [(w, tuple(e)) for w, e in entry["candidates"]]
    assert candidates == [(w, e) for w in C.lane_widths() for e in C.FLAG_CANDIDATES]
    alike = [i for i, same in enumerate(entry["same_bits"]) if same]
    for path, times in entry["us"].items():
        assert len(times) == len(candidates) and min(times) > 0
        among = None if path in C.PER_ROLLOUT_PATHS else alike
        pick = candidates[C.pick_build(times, candidates, path in C.PER_ROLLOUT_PATHS, among)]
        assert (entry["lanes"][path], tuple(entry["extra"][path])) == pick

    # One rollout: the scheduled build at 4 lanes, if it computes the 8-lane builds' bits (AVX-512; not where GCC
    # lowers 8 lanes to pairs of AVX2 registers); a batch: equal times per call, so 8 lanes per rollout, plain.
    monkeypatch.setattr(C, "lane_widths", lambda flags=None: (4, 8))
    monkeypatch.setattr(C, "_time_paths", lambda libs, paths, inputs: {
        p: [0.5 if p == "one" and i == 1 else 1.0 for i in range(len(libs))] for p in paths})  # fmt: skip

    def split(name, **patch):
        for k, v in patch.items():
            monkeypatch.setattr(C, k, v)
        sim = _sim_in(tmp_path / name)
        for lib in (tmp_path / "timed" / "closed_form").glob("*.so"):  # builds already made (not the memo): faster
            shutil.copy(lib, tmp_path / name / "closed_form" / lib.name)
        one, batch = sim.run(x0=x0[1]), sim.run(x0=x0)
        np.testing.assert_array_equal(one.state, batch.state[1])
        np.testing.assert_array_equal(one.tau, batch.tau[1])
        for key, v in one.summary.items():
            np.testing.assert_array_equal(v, np.asarray(batch.summary[key])[1], err_msg=key)
        (entry,) = [v for k, v in json.loads((tmp_path / name / "closed_form" / "flags.json").read_text()).items()
                    if "summary_update" in k]  # fmt: skip
        kernels = [sim.field(*sim.prepare(x0=x)[:2]).steps.kernels[1] for x in (x0[1], x0)]
        return one, entry, kernels[0].target != kernels[1].target

    n_f = len(C.FLAG_CANDIDATES)
    one, entry, two_libraries = split("split")
    assert entry["same_bits"][n_f:] == [True] * n_f  # the batch's pick is 8 lanes: its bits rule
    if entry["same_bits"][1]:
        assert entry["extra"] == {"one": list(C.FLAG_CANDIDATES[1]), "block": []} and two_libraries
        assert entry["lanes"] == {"one": 4, "block": 8}
    else:
        assert entry["extra"] == {"one": [], "block": []} and entry["lanes"] == {"one": 8, "block": 8}
    # Made to disagree, the 4-lane builds are passed over for one rollout: the batch's library runs it
    real = C._bits
    unlike = lambda libs, paths, inputs: {p: [h + (i < n_f) for i, h in enumerate(b)]  # noqa: E731
                                          for p, b in real(libs, paths, inputs).items()}  # fmt: skip
    _, entry, two_libraries = split("unlike", _bits=unlike)
    assert entry["same_bits"] == [False] * n_f + [True] * n_f and not two_libraries
    assert entry["extra"] == {"one": [], "block": []} and entry["lanes"] == {"one": 8, "block": 8}
    monkeypatch.setattr(C, "_time_paths", lambda *a: pytest.fail("timed again"))
    again = _sim_in(tmp_path / "split").run(x0=x0[1])  # a new Simulator: its fields built anew, from the memo
    np.testing.assert_array_equal(again.state, one.state)


def _eval_instructions(asm: str, name: str) -> list[str]:
    """The instruction lines of function ``name`` in GCC's assembly output ``asm``."""
    body = asm.split(f"\n{name}:\n", 1)[1].split("\t.size\t", 1)[0]
    return [ln for ln in body.splitlines() if ln.startswith("\t") and not ln.startswith("\t.")]


@needs_c
def test_eight_lane_kernels_compile_to_512_bit_vectors_for_avx512(tmp_path):
    """Whatever CPU runs the suite, compiled, not run: the (nh,h) kinematic loop's kernels at 8 lanes, with the command
    c.build uses but for ``-march=skylake-avx512`` (an AVX-512 CPU whose tuning prefers 256-bit vectors) in place of
    native, compile (nothing in the prelude is AVX2-only), their block function works on zmm registers and takes
    about as many instructions as at 4 lanes (c.vector_flags; without it GCC 12 split the 8-lane arithmetic into
    256-bit halves: 1725 instructions against 737, 746 at 4 lanes)."""
    if not C.is_gcc(SETTINGS.cc) or "x86" not in platform.machine().lower():
        pytest.skip("GCC for x86 (the 512-bit question is x86's)")
    S_ = jaxmm.NHH
    form = _form(S_, "kinematic", (S_.paper_state(), (S_.paper_gains(), S_.Params(), S_.Params(), S_.paper_task())))
    counts = {}
    for blk in (4, 8):
        cmd, source, _ = C._target(form.c_source, "avx512", tmp_path, SETTINGS.cc, blk)
        assert ("-mprefer-vector-width=512" in cmd) is (blk == 8)
        src = tmp_path / f"k{blk}.c"
        src.write_text(source)
        cmd = [("-march=skylake-avx512" if f == "-march=native" else f) for f in cmd if f != "-shared"]
        subprocess.run([*cmd, "-S", str(src), "-o", str(tmp_path / f"k{blk}.s")], check=True, capture_output=True)
        body = _eval_instructions((tmp_path / f"k{blk}.s").read_text(), f"{form.name}_eval")
        counts[blk] = len(body)
        if blk == 8:
            assert sum("%zmm" in ln for ln in body) > len(body) / 2
    assert counts[8] < 1.2 * counts[4], counts


@needs_c
def test_the_flag_candidates_compute_the_same_bits(tmp_path):
    """The candidates only schedule instructions: the (nh,h) kinematic loop's fused RK4 step (the loop where the
    scheduling was measured to pay) built with each gives the same bits at 64 random states."""
    if not C.is_gcc(SETTINGS.cc):
        pytest.skip("the candidates are GCC's flags (another compiler builds the plain ones only)")
    S_ = jaxmm.NHH
    g, p, task = S_.paper_gains(), S_.Params(), S_.paper_task()
    form = _form(S_, "kinematic", (S_.paper_state(), (g, p, p, task)))
    libs = C._build_all(form.c_source, "flags_bits", tmp_path, SETTINGS.cc, [(C.BLK, e) for e in C.FLAG_CANDIDATES])
    assert len(set(libs)) == len(C.FLAG_CANDIDATES) >= 2
    xs = _random_inputs(S_, 64, seed=11)
    outs = []
    for lib in libs:
        kern = codegen.ffi._registered(form, lib, (), C.BLK)
        step = jax.jit(jax.vmap(lambda y, kern=kern: kern.step(1e-2, y, g, p, task, reference=None)))
        outs.append([np.asarray(v) for v in jax.tree_util.tree_leaves(step(xs))])
    for got in outs[1:]:
        for a, b in zip(outs[0], got, strict=True):
            assert a.tobytes() == b.tobytes()
