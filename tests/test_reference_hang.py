"""The autodiff reference path at batch 4096 completes: no LAPACK custom calls in the rollout.

``jnp.linalg.solve`` / ``cholesky`` / ``solve_triangular`` are LAPACK custom calls on XLA:CPU;
jaxlib 0.10's kernels split a large batch (batch * n^3 >= 2e5, so batch 4096 of 4x4 matrices)
over XLA's intra-op thread pool and block inside a pool thread until the pieces finish. With every
pool thread in such a call at once, the pieces never run: ``Simulator(...).run(x0=x0s)`` on 4096
start states never completed (nhnh on one host device, nhh on two, on a 2-core machine; both pool
threads in ``jax::ParallelBatchMap`` -> ``absl::BlockingCounter::Wait``). The reference path now
uses :mod:`jaxmm.linalg`'s unrolled small-matrix versions (same algorithms, same results to rounding).

The slow tests run each configuration in a fresh subprocess (the host-device count is fixed when
JAX's backend starts) under a timeout; the fast ones check the mechanism and the replacements.
"""

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmm
from jaxmm import linalg

TIMEOUT_S = 600  # a completing run takes 1-3 min on a loaded 2-core machine, compile included

CHILD = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    import jax
    import jaxmm
    jax.config.update("jax_enable_x64", True)
    system, B, devices = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    jaxmm.use_host_devices(devices)
    sim = jaxmm.Simulator(system, t_final=0.1, dt=1e-3, mode="dynamic", rhs="reference")
    x = np.tile(np.asarray(sim.system.paper_state(), np.float64), (B, 1))
    x0 = x + 1e-2 * np.random.default_rng(0).standard_normal(x.shape)  # as benchmarks/throughput.py
    for i in range(2):  # the first call (compile + run) and one steady call
        t0 = time.perf_counter()
        r = sim.run(x0=x0 + i * 1e-6)
        print(f"call {i}: {time.perf_counter() - t0:.1f} s", flush=True)
    end = r.state[:, -1, :]
    assert np.isfinite(end).all(), "non-finite end states"
    print("devices", len(jax.devices()), "max|x_end|", float(np.abs(end).max()), flush=True)
    """
)


@pytest.mark.slow
@pytest.mark.parametrize("system, devices", [("nhnh", 1), ("nhh", 2)])
def test_reference_batch_4096_completes(system, devices):
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    root = os.path.dirname(os.path.dirname(os.path.abspath(jaxmm.__file__)))
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    try:
        out = subprocess.run([sys.executable, "-c", CHILD, system, "4096", str(devices)], env=env, capture_output=True,
                             text=True, timeout=TIMEOUT_S)  # fmt: skip
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"{system} reference rollout, batch 4096, {devices} device(s): no result after {TIMEOUT_S} s "
                    f"(the XLA:CPU LAPACK deadlock); output so far: {e.stdout!r}")  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    assert f"devices {devices} " in out.stdout, out.stdout


@pytest.mark.slow  # compiles the reference rollout and stiffness estimate: ~13 s each
@pytest.mark.parametrize("system", ["nhnh", "nhh"])
def test_compiled_reference_rollout_has_no_lapack_calls(system):
    sim = jaxmm.Simulator(system, t_final=0.002, dt=1e-3, rhs="reference")
    x0 = np.tile(np.asarray(sim.system.paper_state()), (8, 1))
    args, in_axes, _ = sim.prepare(x0=x0)
    field = sim.field(args, in_axes)
    text = sim._jitted.lower(**args, field=field, in_axes=in_axes).as_text()
    assert "lapack" not in text.lower()
    stiff = sim._stiffness_jitted.lower(**args, field=field, in_axes=in_axes).as_text()  # Cholesky, triangular solves
    assert "lapack" not in stiff.lower()


# 4: the largest size the models solve (the reduced inertia of the (nh,nh) loop); the others with -m slow
@pytest.mark.parametrize("n", [4, *(pytest.param(n, marks=pytest.mark.slow) for n in (1, 2, 3, 6))])
def test_small_linalg_agrees_with_lapack(n):
    rng = np.random.default_rng(n)
    A = rng.standard_normal((200, n, n))
    b, B = rng.standard_normal((200, n)), rng.standard_normal((200, n, 3))
    S = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(n)
    vm = lambda f: jax.jit(jax.vmap(f))  # noqa: E731
    cond = np.linalg.cond(A)[:, None]
    for ours, ref in ((vm(linalg.solve)(A, b), vm(jnp.linalg.solve)(A, b[..., None])[..., 0]),):
        scale = np.abs(np.asarray(ref)).max(axis=1, keepdims=True)
        assert (np.abs(np.asarray(ours) - ref) <= 8 * np.finfo(float).eps * cond * scale).all()
    np.testing.assert_allclose(vm(linalg.solve)(A, B), vm(jnp.linalg.solve)(A, B), rtol=1e-9, atol=1e-9)
    L = vm(jnp.linalg.cholesky)(S)
    np.testing.assert_allclose(vm(linalg.cholesky)(S), L, rtol=1e-12, atol=1e-13)
    tri = jax.scipy.linalg.solve_triangular
    for lower, T in ((True, L), (False, jnp.swapaxes(L, 1, 2))):
        ours = vm(lambda t, y, lo=lower: linalg.solve_triangular(t, y, lower=lo))(T, B)
        np.testing.assert_allclose(ours, vm(lambda t, y, lo=lower: tri(t, y, lower=lo))(T, B), rtol=1e-10, atol=1e-12)
    # gradients (jaxmm.tune differentiates through the solves)
    g = lambda f: jax.grad(lambda a: f(a, jnp.ones(n)).sum())(jnp.asarray(A[0]))  # noqa: E731
    np.testing.assert_allclose(g(linalg.solve), g(jnp.linalg.solve), rtol=1e-9, atol=1e-12)


def test_small_linalg_edge_cases():
    np.testing.assert_array_equal(linalg.solve(jnp.array([[0.0, 1.0], [1.0, 0.0]]), jnp.array([2.0, 3.0])), [3.0, 2.0])
    assert not np.isfinite(linalg.solve(jnp.array([[1.0, 2.0], [2.0, 4.0]]), jnp.ones(2))).all()  # singular
    not_pd = jnp.array([[1.0, 2.0], [2.0, 1.0]])
    np.testing.assert_array_equal(np.isnan(linalg.cholesky(not_pd)), np.isnan(jnp.linalg.cholesky(not_pd)))
