"""Rollout throughput of jaxmm against baselines (issue: performance).

Command that produced BENCHMARKS.md (see there for the exact invocations and their split):

    .venv/bin/python benchmarks/throughput.py --steps 100 --batches 1,256,4096 --repeats 3 \\
        --systems nhnh,nhh --modes dynamic,kinematic --dtypes float64,float32 \\
        --impls reference,generated --devices 1,2 [--baselines] [--baseline-batches 256,4096] \\
        [--warm-cache] [--child-timeout 300] [--retries 0] [--out FILE.json]

A tiny smoke run (seconds of work plus the derivations, which are cached under ``$JAXMM_CACHE_DIR``):

    .venv/bin/python benchmarks/throughput.py --steps 5 --batches 8 --repeats 1 --systems nhh \\
        --modes kinematic --dtypes float64 --impls reference,generated,generated-xla --devices 1,2

Each configuration runs in a fresh subprocess (so compile time and peak
resident memory are its own). ``--devices N`` runs that subprocess with
``JAXMM_HOST_DEVICES=N``, which the subprocess passes to
``jaxmm.use_host_devices(N)`` before any JAX computation (N XLA host devices,
the batch sharded over them), so 1 = one core, 2 = both cores. ``--impls``:

- ``reference``: ``Simulator(rhs="reference")``, the autodiff right-hand side;
- ``generated``: ``Simulator()`` (``rhs="generated"``, ``backend="auto"``), the
  generated closed form on its default backend (the C kernels where a compiler
  works, CPU and float64; else generated XLA code);
- ``generated-xla``: ``Simulator(backend="xla")``, the generated closed form as JAX
  code compiled by XLA;
- ``generated-c``: ``Simulator(backend="c")``, the C kernels or an error.

The names of earlier sessions still work (``fast`` = ``generated``, ``fast-xla`` =
``generated-xla``, ``fast-c`` = ``generated-c``) and are recorded under the new names.
Each row records what ran (``Simulator.rhs_kind`` as ``rhs_kind``, the result's
``field_kind``, and the backend). Implementations and device counts of one configuration
run back to back. Timing: compile time = first call minus the median steady
call (for the generated impls the closed-form derivation, or its load from the disk cache,
is timed separately as ``derive_s``); throughput = median of ``--repeats``
steady calls, as microseconds per rollout-step and rollout-steps per second.
Each row records the device platform and kind, the device count and
``os.getloadavg()`` before and after. Settings (cache directory, C compiler) come
from the environment (``jaxmm.Settings.from_env()``: ``JAXMM_CACHE_DIR``,
``JAXMM_CC``/``CC``).

``--warm-cache`` (``generated``, batch > 1 only) reruns each generated configuration in a
second fresh subprocess sharing a fresh JAX persistent compilation cache
(``jax_compilation_cache_dir``, min compile time 0) and a fresh
``$JAXMM_CACHE_DIR``: the first process pays derivation + XLA compile cold, the
second loads both from disk.

``--baselines`` adds, on the same closed loop (same start state after
``initial_state``, gains, parameters, task), same dt and step count, float64:

- scipy ``solve_ivp`` (RK45, rtol 1e-8, atol 1e-10), one rollout at a time,
  calling the generated NumPy right-hand side on (n_x,) arrays (what a user
  would otherwise write), and the same loop calling the jitted JAX reference
  right-hand side; time per step-equivalent = wall / (rollouts * steps);
- NumPy-vectorised fixed-step RK4 over the batch, generated NumPy right-hand side;
- diffrax ``diffeqsolve`` (``RK4()``, constant step dt, ``SaveAt(t1=True)``),
  vmapped over the batch, jitted, on the project's generated right-hand side
  (xdot only: the field's ``rate``; ``--baseline-rhs``: ``generated`` = the default
  backend, the C kernel, ``generated-xla`` = XLA) and on the reference right-hand
  side, on 1 and 2 host devices (batch split with shard_map, as Simulator splits it).
  Skipped with a note when diffrax is not installed.

It also reports float32 against float64 end-state differences for the same
rollouts (max over the batch and the state), generated against reference and 1
against 2 devices. Results print as Markdown tables and, with ``--out``, as JSON.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

_TMP = None  # folder the children write end states to
CHILD_TIMEOUT = 300  # seconds per subprocess (--child-timeout)
RETRIES = 0  # extra attempts after a timeout (--retries)

# --impls: name -> (Simulator's rhs, its backend); earlier sessions' names map onto these
IMPLS = {"reference": ("reference", "auto"), "generated": ("generated", "auto"),
         "generated-xla": ("generated", "xla"), "generated-c": ("generated", "c")}  # fmt: skip
# --baseline-rhs (diffrax): name -> backend of the generated field, None = the autodiff reference
BASELINE_RHS = {"generated": "auto", "generated-xla": "xla", "generated-c": "c", "reference": None}
OLD_NAMES = {"fast": "generated", "fast-xla": "generated-xla", "fast-c": "generated-c"}


def _names(arg, known, flag):
    """A comma-separated list of impl names, earlier sessions' names translated; SystemExit on an unknown one."""
    out = [OLD_NAMES.get(n, n) for n in arg.split(",") if n]
    bad = [n for n in out if n not in known]
    if bad:
        raise SystemExit(f"{flag}: unknown {', '.join(bad)}; expected {', '.join(known)} (or {', '.join(OLD_NAMES)})")
    return out


def _setup(dtype, jax_cache=None):
    """JAX set up for one child process: host devices first (before any JAX computation; the count from
    $JAXMM_HOST_DEVICES, which _run_child sets, else one per core), then x64 and the compilation cache.
    Returns (jax, jaxmm.Settings from the environment)."""
    import jax

    import jaxmm

    settings = jaxmm.Settings.from_env()
    jaxmm.use_host_devices(settings.host_devices, xla_flags=settings.xla_flags)
    jax.config.update("jax_enable_x64", dtype == "float64")
    if jax_cache:
        jax.config.update("jax_compilation_cache_dir", jax_cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    return jax, settings


def _device_info(jax):
    d = jax.devices()
    return dict(platform=d[0].platform, device_kind=d[0].device_kind, n_devices=len(d))


def _rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _batch_x0(system, B, dtype, seed=0):
    """B start states: the paper start plus N(0, 1e-2) noise (the same for every implementation and dtype)."""
    x = np.tile(np.asarray(system.paper_state(), np.float64), (B, 1))
    x = x + 1e-2 * np.random.default_rng(seed).standard_normal(x.shape)
    return x.astype(dtype)


def bench_one(system_name, mode, B, dtype, steps, repeats, impl, save, dt=1e-3, jax_cache=None):
    jax, settings = _setup(dtype, jax_cache)
    import jaxmm
    from jaxmm import fields

    load0 = os.getloadavg()
    rhs, backend = IMPLS[OLD_NAMES.get(impl, impl)]
    sim = jaxmm.Simulator(system_name, t_final=steps * dt, dt=dt, mode=mode, dtype=dtype, rhs=rhs, backend=backend,
                          settings=settings, log=None)  # fmt: skip
    S = sim.system
    x0 = _batch_x0(S, B, dtype) if B > 1 else np.asarray(S.paper_state(), dtype)
    derive_s = 0.0
    if rhs == "generated":
        # the derivation (or its disk-cache load) alone; sim.run below finds it in the process's cache
        t = sim.templates()
        cast = lambda tree: jax.tree_util.tree_map(lambda a: np.asarray(a, dtype), tree)  # noqa: E731
        t0 = time.perf_counter()
        fields.closed_form_of(S, mode=mode, coriolis="christoffel", correction=True, exact_model=True,
                              example=(x0.reshape(-1, S.n_x)[0], (cast(t["gains"]), cast(t["plant"]),
                                                                  cast(t["plant"]), cast(t["task"]))),
                              settings=settings)  # fmt: skip
        derive_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    r = sim.run(x0=x0)
    first = time.perf_counter() - t0
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        r = sim.run(x0=x0 + (i + 1) * 1e-6)
        times.append(time.perf_counter() - t0)
    # the end states of the last call (x0 + repeats * 1e-6), for the cross-comparisons
    np.save(save, np.asarray(r.state[..., -1, :], np.float64))
    med = statistics.median(times)
    us = med / (B * sim.n_steps) * 1e6
    return dict(kind="jaxmm", system=system_name, mode=mode, batch=B, dtype=dtype, impl=OLD_NAMES.get(impl, impl),
                backend=sim.backend, rhs_kind=sim.rhs_kind, field_kind=r.field_kind, steps=sim.n_steps,
                compile_s=first - med, derive_s=derive_s, median_s=med, times_s=times, us_per_rollout_step=us,
                rollout_steps_per_s=1e6 / us, peak_rss_mb=_rss_mb(), n_traces=sim.n_traces,
                load_before=load0, load_after=os.getloadavg(), jax_cache=bool(jax_cache), save=save,
                **_device_info(jax))  # fmt: skip


def _loop(system_name, mode, settings, dtype="float64", dt=1e-3, steps=100):
    """The Simulator's closed loop as plain values: (sim, gains, plant, task) as NumPy trees."""
    import jax

    import jaxmm

    sim = jaxmm.Simulator(system_name, t_final=steps * dt, dt=dt, mode=mode, dtype=dtype, settings=settings)
    t = jax.tree_util.tree_map(lambda a: np.asarray(a, dtype), sim.templates())
    return sim, t["gains"], t["plant"], t["task"]


def _start_states(S, B, g, p, task, mode):
    """Rollout start states exactly as the Simulator forms them (initial_state of the noisy paper start)."""
    import jax

    x0 = _batch_x0(S, B, "float64")
    f = jax.jit(jax.vmap(lambda x: S.initial_state(x, g, p, task, mode)))
    return np.asarray(f(x0))


def _numpy_rhs(S, mode, g, p, task, x_example, settings):
    from jaxmm import fields
    from jaxmm.fastpath import namespaces

    cf = fields.closed_form_of(S, mode=mode, coriolis="christoffel", correction=True, exact_model=True,
                               example=(x_example, (g, p, p, task)), settings=settings)  # fmt: skip
    # exact model: the closed form takes (x, gains, nominal, task)
    return lambda x: cf(x, g, p, task, ops=namespaces.NUMPY)[0]  # x (n_x,) or (batch, n_x)


def bench_scipy(system_name, mode, steps, n_rollouts=3, dt=1e-3, rhs="numpy"):
    jax, settings = _setup("float64")
    from scipy.integrate import solve_ivp

    load0 = os.getloadavg()
    sim, g, p, task = _loop(system_name, mode, settings, dt=dt, steps=steps)
    S = sim.system
    xs = _start_states(S, n_rollouts, g, p, task, mode)
    if rhs == "numpy":
        f = _numpy_rhs(S, mode, g, p, task, xs[0], settings)
        fun = lambda t, x: f(x)  # noqa: E731
        label = "scipy solve_ivp RK45 rtol 1e-8 atol 1e-10, per rollout, generated NumPy rhs"
    else:
        fj = jax.jit(lambda x: S.rhs(x, g, p, p, task, mode=mode)[0])
        fj(xs[0]).block_until_ready()
        fun = lambda t, x: np.asarray(fj(x))  # noqa: E731
        label = "scipy solve_ivp RK45 rtol 1e-8 atol 1e-10, per rollout, jitted JAX reference rhs"
    fun(0.0, xs[0])
    times, nfev, ends = [], [], []
    for x0 in xs:
        t0 = time.perf_counter()
        sol = solve_ivp(fun, (0.0, steps * dt), x0, method="RK45", rtol=1e-8, atol=1e-10)
        times.append(time.perf_counter() - t0)
        nfev.append(sol.nfev)
        ends.append(sol.y[:, -1])
    us = statistics.median(times) / steps * 1e6
    return dict(kind="baseline", baseline=f"scipy-{rhs}", label=label, system=system_name, mode=mode, batch=1,
                n_rollouts=n_rollouts, steps=steps, times_s=times, nfev=nfev, us_per_rollout_step=us,
                rollout_steps_per_s=1e6 / us, end_states=np.asarray(ends).tolist(), load_before=load0,
                load_after=os.getloadavg(), peak_rss_mb=_rss_mb(), **_device_info(jax))  # fmt: skip


def bench_numpy_rk4(system_name, mode, B, steps, repeats, dt=1e-3):
    jax, settings = _setup("float64")
    load0 = os.getloadavg()
    sim, g, p, task = _loop(system_name, mode, settings, dt=dt, steps=steps)
    S = sim.system
    x0 = _start_states(S, B, g, p, task, mode)
    f = _numpy_rhs(S, mode, g, p, task, x0[0], settings)

    from jaxmm import rk4_step  # plain arithmetic on f's values: runs on NumPy arrays as they are

    def run(x):
        for _ in range(steps):
            x, _ = rk4_step(lambda y: (f(y), None), x, dt)
        return x

    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        xe = run(x0)
        times.append(time.perf_counter() - t0)
    us = statistics.median(times) / (B * steps) * 1e6
    return dict(kind="baseline", baseline="numpy-rk4", label="NumPy-vectorised RK4 over the batch, generated "
                "NumPy rhs", system=system_name, mode=mode, batch=B, steps=steps, times_s=times,
                us_per_rollout_step=us, rollout_steps_per_s=1e6 / us, end_states=xe[:4].tolist(),
                load_before=load0, load_after=os.getloadavg(), peak_rss_mb=_rss_mb(), **_device_info(jax))  # fmt: skip


def _diffrax_rk4():
    """Classical RK4 as a diffrax explicit Runge-Kutta solver (diffrax 0.7 ships no RK4 class)."""
    import diffrax

    class RK4(diffrax.AbstractERK):
        tableau = diffrax.ButcherTableau(
            c=np.array([0.5, 0.5, 1.0]), b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]), b_error=np.zeros(4),
            a_lower=(np.array([0.5]), np.array([0.0, 0.5]), np.array([0.0, 0.0, 1.0])))  # fmt: skip
        interpolation_cls = diffrax.ThirdOrderHermitePolynomialInterpolation.from_k

        def order(self, terms):
            return 4

    return RK4()


def bench_diffrax(system_name, mode, B, steps, repeats, rhs="generated", dt=1e-3):
    jax, settings = _setup("float64")
    import diffrax

    from jaxmm import fields
    from jaxmm.simulate import batch_sharding

    load0 = os.getloadavg()
    rhs = OLD_NAMES.get(rhs, rhs)
    sim, g, p, task = _loop(system_name, mode, settings, dt=dt, steps=steps)
    S = sim.system
    x0 = _start_states(S, B, g, p, task, mode)
    opts = dict(mode=mode, coriolis="christoffel", correction=True, exact_model=True)
    if BASELINE_RHS[rhs] is not None:  # the generated field, built here (before jit); xdot alone
        field = fields.generated_field(S, **opts, example=(x0[0], (g, p, p, task)), backend=BASELINE_RHS[rhs],
                                       settings=settings)  # fmt: skip
        f, rhs_kind = field.rate, field.kind
    else:
        ref = fields.reference_field(S, **opts)
        f, rhs_kind = (lambda x, args: ref(x, args)[0]), ref.kind
    term = diffrax.ODETerm(lambda t, y, args: f(y, (g, p, p, task)))
    solver = diffrax.RK4() if hasattr(diffrax, "RK4") else _diffrax_rk4()

    def one(x):
        sol = diffrax.diffeqsolve(term, solver, 0.0, steps * dt, dt, x, saveat=diffrax.SaveAt(t1=True),
                                  stepsize_controller=diffrax.ConstantStepSize(), max_steps=steps + 1)  # fmt: skip
        return sol.ys[-1]

    sh = batch_sharding(B)
    # split explicitly, as Simulator does (XLA cannot partition the C kernel's custom call)
    fn = jax.jit(jax.vmap(one) if sh is None else jax.shard_map(jax.vmap(one), mesh=sh.mesh, in_specs=sh.spec,
                                                                 out_specs=sh.spec, check_vma=False))  # fmt: skip
    put = (lambda a: jax.device_put(a, sh)) if sh is not None else (lambda a: a)  # noqa: E731
    t0 = time.perf_counter()
    fn(put(x0)).block_until_ready()
    first = time.perf_counter() - t0
    times = []
    for i in range(repeats):
        xi = put(x0 + (i + 1) * 1e-6)
        t0 = time.perf_counter()
        xe = fn(xi).block_until_ready()
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    us = med / (B * steps) * 1e6
    return dict(kind="baseline", baseline=f"diffrax-{rhs}", label=f"diffrax RK4 constant step, vmapped, {rhs} rhs",
                rhs_kind=rhs_kind,
                system=system_name, mode=mode, batch=B, steps=steps, times_s=times, compile_s=first - med,
                us_per_rollout_step=us, rollout_steps_per_s=1e6 / us, sharded=sh is not None,
                end_states=np.asarray(xe[:4]).tolist(), load_before=load0, load_after=os.getloadavg(),
                peak_rss_mb=_rss_mb(), **_device_info(jax))  # fmt: skip


def _child(argv):
    kind, *rest = argv
    fn = {"jaxmm": bench_one, "scipy": bench_scipy, "numpy_rk4": bench_numpy_rk4, "diffrax": bench_diffrax}[kind]
    print(json.dumps(fn(**json.loads(rest[0]))))


def _run_child(kind, devices=None, env=None, **kw):
    e = dict(os.environ)
    # the device count comes from $JAXMM_HOST_DEVICES alone (an explicit XLA flag would win over it)
    e["XLA_FLAGS"] = " ".join(f for f in e.get("XLA_FLAGS", "").split() if "host_platform_device_count" not in f)
    if devices is not None:
        e["JAXMM_HOST_DEVICES"] = str(devices)
    e.update(env or {})
    for attempt in range(1, RETRIES + 2):
        t0 = time.perf_counter()
        try:
            out = subprocess.run([sys.executable, __file__, "--child", kind, json.dumps(kw)], capture_output=True,
                                 text=True, env=e, timeout=CHILD_TIMEOUT)  # fmt: skip
            break
        except subprocess.TimeoutExpired:
            # seen in BENCHMARKS.md: an XLA CPU execution that never completed (both pool threads blocked in
            # LAPACK custom calls; fixed by jaxmm.linalg, see tests/test_reference_hang.py); kept as a guard
            print(f"<!-- {kind} {kw} timed out after {CHILD_TIMEOUT} s (attempt {attempt}) -->", flush=True)
            if attempt == RETRIES + 1:
                return dict(kind=kind, **kw, devices=devices, error=[f"hung: timed out after {CHILD_TIMEOUT} s "
                                                                     f"({attempt} attempts)"])  # fmt: skip
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        return dict(kind=kind, **kw, devices=devices, error=out.stderr.strip().splitlines()[-3:])
    r = json.loads(out.stdout.strip().splitlines()[-1])
    r["process_wall_s"] = wall
    r["devices_requested"] = devices
    return r


def _load(r):
    return f"{r['load_before'][0]:.1f}/{r['load_after'][0]:.1f}"


def _save_path(sysname, mode, dtype, B, impl, dev):
    return os.path.join(_TMP, f"{sysname}_{mode}_{dtype}_{B}_{impl}_{dev}.npy")


def main():
    global _TMP, CHILD_TIMEOUT, RETRIES
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        return _child(sys.argv[2:])
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--batches", default="1,256,4096")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--systems", default="nhnh,nhh")
    ap.add_argument("--modes", default="dynamic,kinematic")
    ap.add_argument("--dtypes", default="float64,float32")
    ap.add_argument("--impls", default="reference,generated",
                    help=f"comma-separated: {', '.join(IMPLS)} (old names: {', '.join(OLD_NAMES)})")  # fmt: skip
    ap.add_argument("--devices", default="1,2", help="host-device counts (each child's jaxmm.use_host_devices); "
                    "batch 1 uses the first")  # fmt: skip
    ap.add_argument("--warm-cache", action="store_true")
    ap.add_argument("--baselines", action="store_true")
    ap.add_argument("--baseline-batches", default="256,4096")
    ap.add_argument("--baseline-modes", default=None, help="modes for the baselines (default: --modes)")
    ap.add_argument("--baseline-rhs", default="generated,generated-xla,reference",
                    help="right-hand sides for the diffrax baselines (generated = the default backend's xdot, "
                    "the C kernel where it runs)")  # fmt: skip
    ap.add_argument("--scipy-rollouts", type=int, default=3)
    ap.add_argument("--no-jaxmm", action="store_true", help="baselines only")
    ap.add_argument("--child-timeout", type=float, default=300, help="seconds per subprocess")
    ap.add_argument("--retries", type=int, default=0, help="extra attempts after a timeout")
    ap.add_argument("--out")
    a = ap.parse_args()
    CHILD_TIMEOUT, RETRIES = a.child_timeout, a.retries
    _TMP = tempfile.mkdtemp(prefix="jaxmm_bench_")
    systems, modes, dtypes = a.systems.split(","), a.modes.split(","), a.dtypes.split(",")
    impls, devices = _names(a.impls, IMPLS, "--impls"), [int(d) for d in a.devices.split(",")]
    baseline_rhs = _names(a.baseline_rhs, BASELINE_RHS, "--baseline-rhs")
    all_batches = [int(b) for b in a.batches.split(",")]
    batches = all_batches if not a.no_jaxmm else []
    rows = []
    print(f"load average at start: {os.getloadavg()}")
    print("| system | mode | batch | dtype | impl | devices | us/rollout-step | rollout-steps/s | compile s | "
          "derive s | peak RSS MB | device | load before/after |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for sysname in systems:
        for mode in modes:
            for dtype in dtypes:
                for B in batches:
                    for impl in impls:
                        for dev in devices if B > 1 else devices[:1]:
                            save = _save_path(sysname, mode, dtype, B, impl, dev)
                            kw = dict(system_name=sysname, mode=mode, B=B, dtype=dtype, steps=a.steps,
                                      repeats=a.repeats, impl=impl, save=save)  # fmt: skip
                            r = _run_child("jaxmm", devices=dev, **kw)
                            rows.append(r)
                            if "error" in r:
                                print(f"| {sysname} | {mode} | {B} | {dtype} | {impl} | {dev} | error: {r['error']} |",
                                      flush=True)  # fmt: skip
                                continue
                            print(f"| {sysname} | {mode} | {B} | {dtype} | {impl} ({r['backend'] or 'autodiff'}) | "
                                  f"{r['n_devices']} | "
                                  f"{r['us_per_rollout_step']:.3g} | {r['rollout_steps_per_s']:.3g} | "
                                  f"{r['compile_s']:.1f} | {r['derive_s']:.1f} | {r['peak_rss_mb']:.0f} | "
                                  f"{r['platform']} {r['device_kind']} | {_load(r)} |", flush=True)  # fmt: skip
    if a.warm_cache:
        print("\nCompile with cold and warm on-disk caches (fresh JAX compilation cache + fresh JAXMM_CACHE_DIR):")
        print("| system | mode | batch | dtype | devices | process | derive s | compile s | load |")
        print("|---|---|---|---|---|---|---|---|---|")
        for sysname in systems:
            for mode in modes:
                for dtype in dtypes:
                    for B in [b for b in all_batches if b > 1][-1:]:
                        dev = devices[-1]
                        d = tempfile.mkdtemp(prefix="jaxmm_cc_")
                        env = dict(JAXMM_CACHE_DIR=os.path.join(d, "jaxmm"))
                        for which in ("cold", "warm"):
                            kw = dict(system_name=sysname, mode=mode, B=B, dtype=dtype, steps=a.steps, repeats=1,
                                      impl="generated", save=os.path.join(d, f"{which}.npy"),
                                      jax_cache=os.path.join(d, "xla"))  # fmt: skip
                            r = _run_child("jaxmm", devices=dev, env=env, **kw)
                            r["cache"] = which
                            rows.append(r)
                            if "error" in r:
                                print(f"| {sysname} | {mode} | {B} | {dtype} | {dev} | {which} | error: {r['error']} |")
                                continue
                            print(f"| {sysname} | {mode} | {B} | {dtype} | {r['n_devices']} | {which} | "
                                  f"{r['derive_s']:.1f} | {r['compile_s']:.1f} | {_load(r)} |", flush=True)  # fmt: skip
    # cross-comparisons of end states (the same rollouts, x0 + repeats * 1e-6)
    print("\nEnd-state differences, same rollouts (max |diff| over batch and state):")
    ends = {}
    for r in rows:
        if r.get("kind") == "jaxmm" and "error" not in r and not r.get("jax_cache"):
            key = (r["system"], r["mode"], r["dtype"], r["batch"], r["impl"], r["devices_requested"])
            ends[key] = np.load(_save_path(*key))
    for (s, m, dt_, B, impl, dev), e in sorted(ends.items()):
        if dt_ == "float32" and (s, m, "float64", B, impl, dev) in ends:
            d = float(np.max(np.abs(e - ends[(s, m, "float64", B, impl, dev)])))
            print(f"- float32 vs float64: {s} {m} batch {B} {impl} devices {dev}, {a.steps} steps: {d:.3g}")
            rows.append(dict(kind="diff", what="float32-float64", system=s, mode=m, batch=B, impl=impl, devices=dev,
                             max_abs=d, steps=a.steps))  # fmt: skip
        if impl.startswith("generated") and (s, m, dt_, B, "reference", dev) in ends:
            d = float(np.max(np.abs(e - ends[(s, m, dt_, B, "reference", dev)])))
            print(f"- {impl} vs reference: {s} {m} batch {B} {dt_} devices {dev}: {d:.3g}")
            rows.append(dict(kind="diff", what=f"{impl}-reference", system=s, mode=m, batch=B, dtype=dt_,
                             devices=dev, max_abs=d, steps=a.steps))  # fmt: skip
        if dev != 1 and (s, m, dt_, B, impl, 1) in ends:
            d = float(np.max(np.abs(e - ends[(s, m, dt_, B, impl, 1)])))
            print(f"- {dev} vs 1 devices: {s} {m} batch {B} {dt_} {impl}: {d:.3g}")
            rows.append(dict(kind="diff", what=f"devices{dev}-devices1", system=s, mode=m, batch=B, dtype=dt_,
                             impl=impl, max_abs=d, steps=a.steps))  # fmt: skip
    if a.baselines:
        print("\nBaselines (float64, same closed loop, dt and step count):")
        print("| system | mode | baseline | batch | devices | us/rollout-step | rollout-steps/s | compile s | "
              "peak RSS MB | load before/after |")  # fmt: skip
        print("|---|---|---|---|---|---|---|---|---|---|")
        bmodes = (a.baseline_modes or a.modes).split(",")
        bb = [int(b) for b in a.baseline_batches.split(",")]
        have_diffrax = importlib.util.find_spec("diffrax") is not None
        if not have_diffrax:
            print("<!-- diffrax is not installed: its baselines are skipped -->", flush=True)
        for sysname in systems:
            for mode in bmodes:
                jobs = [("scipy", None, dict(rhs="numpy", n_rollouts=a.scipy_rollouts)),
                        ("scipy", None, dict(rhs="jax", n_rollouts=a.scipy_rollouts))]  # fmt: skip
                jobs += [("numpy_rk4", None, dict(B=B, repeats=a.repeats)) for B in bb]
                jobs += [("diffrax", dev, dict(B=B, repeats=a.repeats, rhs=rhs))
                         for B in bb for rhs in baseline_rhs for dev in devices if have_diffrax]  # fmt: skip
                for kind, dev, kw in jobs:
                    r = _run_child(kind, devices=dev if dev is not None else 1, system_name=sysname, mode=mode,
                                   steps=a.steps, **kw)  # fmt: skip
                    rows.append(r)
                    name = r.get("baseline", kind)
                    if "error" in r:
                        print(f"| {sysname} | {mode} | {name} | {kw.get('B', 1)} | {dev} | error: {r['error']} |",
                              flush=True)  # fmt: skip
                        continue
                    c = f"{r['compile_s']:.1f}" if "compile_s" in r else ""
                    print(f"| {sysname} | {mode} | {name} | {r['batch']} | {r['n_devices']} | "
                          f"{r['us_per_rollout_step']:.4g} | {r['rollout_steps_per_s']:.3g} | {c} | "
                          f"{r['peak_rss_mb']:.0f} | {_load(r)} |", flush=True)  # fmt: skip
    if a.out:
        with open(a.out, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
