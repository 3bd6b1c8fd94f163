"""Empirical boundaries vs the sufficient conditions (jaxmm.conditions): the boundary finder on a
scalar system, Kmax sampling against brute force on a 2-D slice, and one tiny study end to end
through the ``conditions`` command (one compilation, about 20 s on 2 shared cores)."""

from __future__ import annotations

import argparse
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import xarray as xr

from jaxmm import NHNH, InputError
from jaxmm.studies import conditions as C

# --- the boundary finder -------------------------------------------------------------


def _scalar_all_converge(g, x0s, t_final=2.0, dt=0.01):
    """xdot = (1 - g) x by RK4 from every x0: does |x| decay for all of them?"""
    a = 1.0 - g
    x = np.array(x0s, dtype=float)
    for _ in range(int(round(t_final / dt))):
        k1 = a * x
        k2 = a * (x + 0.5 * dt * k1)
        k3 = a * (x + 0.5 * dt * k2)
        k4 = a * (x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return bool(np.all(np.abs(x) < np.abs(x0s)))


def test_boundary_recovers_scalar_threshold():
    gains = np.geomspace(0.1, 10.0, 12)  # 1 is not a grid value
    x0s = np.array([-2.0, 0.3, 1.5])
    flags = [_scalar_all_converge(g, x0s) for g in gains]
    b = C.empirical_boundary(gains, flags)
    assert b.found and b.monotone
    assert b.lower < 1.0 <= b.value
    i = int(np.searchsorted(gains, b.value))
    assert b.value == pytest.approx(gains[i]) and b.lower == pytest.approx(gains[i - 1])
    assert b.uncertainty == pytest.approx(gains[i] - gains[i - 1])
    # unsorted input gives the same answer
    perm = np.random.default_rng(1).permutation(len(gains))
    b2 = C.empirical_boundary(gains[perm], np.asarray(flags)[perm])
    assert (b2.value, b2.lower) == (b.value, b.lower)


def test_boundary_special_cases():
    g = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    nm = C.empirical_boundary(g, [False, True, False, True, True])  # non-monotone
    assert nm.found and not nm.monotone and (nm.lower, nm.value, nm.uncertainty) == (3.0, 4.0, 1.0)
    never = C.empirical_boundary(g, [False] * 5)
    assert not never.found and never.value is None and "not found" in never.note
    top_fails = C.empirical_boundary(g, [False, True, True, True, False])
    assert not top_fails.found
    every = C.empirical_boundary(g, [True] * 5)
    assert every.found and every.value == 1.0 and every.lower is None and every.uncertainty is None
    with pytest.raises(InputError):
        C.empirical_boundary(g, [True, False])


def test_converged_mask_and_kmax_along():
    out = np.array([[0, 1, 1], [2, 1, 5]])
    ini = np.ones((2, 3, 2))
    fin = np.full((2, 3, 2), 0.5)
    fin[0, 2, 1] = 2.0  # not decaying
    rate = np.ones((2, 3, 2))
    kl = np.array([[1.0, 7.0, np.nan], [2.0, 3.0, 4.0]])
    ds = xr.Dataset(
        dict(outcome=(("gains.K2", "sample"), out), initial_error=(("gains.K2", "sample", "subsystem"), ini),
             final_error=(("gains.K2", "sample", "subsystem"), fin), rate=(("gains.K2", "sample", "subsystem"), rate),
             max_kl_norm=(("gains.K2", "sample"), kl)),
        coords={"gains.K2": [1.0, 10.0], "sample": [0, 1, 2], "x0.th1": ("sample", [0.1, 0.2, 0.3])},
    )  # fmt: skip
    assert C.converged_mask(ds, "strict").tolist() == [[True, False, False], [False, False, False]]
    assert C.converged_mask(ds, "decay").tolist() == [[True, True, False], [False, True, False]]
    k, at = C.kmax_along(ds)
    assert k == 7.0 and at["gains.K2"] == 1.0 and at["sample"] == 1 and at["x0.th1"] == pytest.approx(0.2)
    with pytest.raises(InputError):
        C.converged_mask(ds, "loose")


# --- Kmax over a region ------------------------------------------------------------------


def test_kmax_region_matches_brute_force_on_a_slice():
    params, path = NHNH.Params(), NHNH.paper_task().arm_path
    c = np.asarray(NHNH.paper_state()[3:6])
    hw = 0.1
    box = np.array([[c[0] - hw, c[0] + hw], [c[1] - hw, c[1] + hw], [c[2], c[2]]])  # th3 fixed
    kmax, at = C.estimate_kmax_region(params, path, box, 4096, seed=3)
    assert at[2] == c[2] and np.all((at[:2] >= box[:2, 0]) & (at[:2] <= box[:2, 1]))
    assert kmax == pytest.approx(float(C.kl_norm(jnp.asarray(at), params, path)), rel=1e-12)
    n = 161
    t1, t2 = np.linspace(*box[0], n), np.linspace(*box[1], n)
    T1, T2 = np.meshgrid(t1, t2, indexing="ij")
    th = np.stack([T1.ravel(), T2.ravel(), np.full(T1.size, c[2])], axis=1)
    grid = np.asarray(jax.jit(jax.vmap(lambda t: C.kl_norm(t, params, path)))(jnp.asarray(th))).reshape(n, n)
    assert np.all(np.isfinite(grid))
    h = t1[1] - t1[0]
    lip = max(np.abs(np.diff(grid, axis=0)).max(), np.abs(np.diff(grid, axis=1)).max()) / h  # slope bound
    brute = grid.max()
    # the samples cannot beat the true sup (<= grid max + lip * h), and 4096 samples in the square come
    # within a few grid spacings of the maximiser
    assert kmax <= brute + lip * h
    assert kmax >= brute - lip * 5 * h
    assert kmax > float(C.kl_norm(jnp.asarray(c), params, path))  # the slice's sup is above the centre value
    with pytest.raises(InputError):
        C.estimate_kmax_region(params, path, box[:2], 10)


# --- specs, CLI, bad input ----------------------------------------------------------------


def test_build_spec_box_around_paper_start():
    gains = np.geomspace(0.05, 5.0, 3)
    spec = C.build_spec("nhnh", "Lambda", gains=gains, samples=4, t_final=1.0, dt=1e-3)
    assert spec.dims == ("gains.Lambda", "sample") and spec.shape == (3, 4) and spec.mode == "dynamic"
    th1_lo, th1_hi = spec.montecarlo.box["x0.th1"]
    assert th1_lo < float(NHNH.paper_state()[3]) < th1_hi
    assert C.study_dt("nhnh", "K2", [500.0]) * 500.0 * C.STIFFNESS_PER_GAIN < 2.0
    assert C.study_dt("nhnh", "k3", [5.0]) == C.DT_CAP


def _parser():
    from jaxmm.cli import conditions as cli_conditions

    p = argparse.ArgumentParser(prog="jaxmm")
    sub = p.add_subparsers(dest="command", required=True)
    cli_conditions.add_parser(sub)
    return p


def _ctx(argv=()):
    from jaxmm.cli._common import Context
    from jaxmm.runtime import Settings

    return Context(argv=list(argv), settings=Settings(), quiet=True)


@pytest.mark.parametrize(
    "argv",
    [
        ["--system", "nhh", "--conditions", "K2"],  # not a Theorem 1 condition
        ["--system", "nhnh", "--conditions", ","],
        ["--system", "nhnh", "--points", "1"],
        ["--system", "nhnh", "--samples", "0"],
        ["--system", "nhnh", "--t-final", "-1"],
        ["--system", "nhnh", "--dt", "nan"],
    ],
)
def test_bad_input_rejected_before_compute(argv, tmp_path):
    args = _parser().parse_args(["conditions", *argv, "--out", str(tmp_path / "o")])
    with pytest.raises(InputError, match=r"--(conditions|points|samples|t-final|dt)"):
        args.func(args, _ctx())
    assert not (tmp_path / "o").exists()


def test_bad_input_out_is_file_and_unknown_system(tmp_path):
    f = tmp_path / "f"
    f.write_text("x")
    args = _parser().parse_args(["conditions", "--system", "nhnh", "--out", str(f)])
    with pytest.raises(InputError, match="--out"):
        args.func(args, _ctx())
    with pytest.raises(SystemExit):
        _parser().parse_args(["conditions", "--system", "nhx", "--out", str(tmp_path)])
    with pytest.raises(InputError, match="not a condition"):
        C.condition_study("nhh", "Lambda", tmp_path / "s")


def test_tiny_study_end_to_end_through_cli(tmp_path, capsys):
    """Two rounds of a K2 study (3 gains x 2 starts, 0.05 s): the files, the rounds' sweeps with the same
    starts, a bracket that follows from the evaluations, counts instead of a bare yes/no."""
    from jaxmm.studies.sweep.store import open_results

    out = tmp_path / "cond"
    argv = ["conditions", "--system", "nhnh", "--conditions", "K2", "--samples", "2", "--points", "3",
            "--max-rounds", "2", "--t-final", "0.05", "--out", str(out), "-q"]  # fmt: skip
    args = _parser().parse_args(argv)
    assert args.func(args, _ctx(argv)) == 0
    printed = capsys.readouterr().out
    fig, md, js = out / "condition_K2.png", out / "conditions.md", out / "conditions.json"
    for p in (fig, md, js):
        assert p.is_file() and p.stat().st_size > 0 and str(p) in printed
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    (row,) = json.loads(js.read_text())
    assert row["gain"] == "K2" and row["rounds"] == 2 and len(row["evaluations"]) == 6
    rounds = [open_results(d) for d in row["round_dirs"]]
    assert [len(r["gains_K2"]) for r in rounds] == [3, 3]
    for key in ("init_l", "init_theta_err", "x0_th1", "x0_th3"):  # the Monte-Carlo starts held fixed
        np.testing.assert_array_equal(rounds[0][key].values, rounds[1][key].values)
    ev = row["evaluations"]
    b = C.empirical_boundary([e["gain"] for e in ev], [e["passed"] for e in ev])
    if row["status"] == C.NO_FAILURE:
        assert row["failing"] is None and row["passing"] == min(e["gain"] for e in ev)
    elif b.found:
        assert (row["failing"], row["passing"]) == (b.lower, b.value)
    assert row["kmax_along"] > 0 and row["kmax_region"] >= row["kmax_along"] * 0.5
    assert row["theoretical_bound"] == pytest.approx(0.5 * row["kmax_along"] ** 2)
    assert row["theoretical_bound_paper_start"] == pytest.approx(0.5 * 3.2649191**2, rel=1e-6)
    assert "gains.K2" in row["kmax_along_at"] and len(row["kmax_region_at"]) == 3
    ly = row["lyapunov"]
    assert ly["runs"] == 12 and isinstance(ly["statement"], str) and "True" not in ly["statement"]
    assert ly["with_increase"] == sum(e["lyapunov_increases"] for e in ev)
    assert "increases_only_where_violated" not in row
    assert "converge within t = 0.05 s" in row["criterion_text"] and "arm error" in row["criterion_text"]
    assert row["horizon"]["t_final"] == 0.05 and not row["horizon"]["auto"]
    assert any("shorter than 3 time constants" in w and "velocity-error loop" in w for w in row["warnings"])
    assert all(e["dt"] * e["gain"] * C.STIFFNESS_PER_GAIN < 2.0 for e in ev)
    text = md.read_text()
    assert "K2 > Kmax^2/2" in text and "Convergence criterion:" in text and row["headline"] in text
    assert row["headline"] in printed and ly["statement"] in printed
    # a second run into the same directory is refused, naming --out
    with pytest.raises(InputError, match="--out"):
        args.func(args, _ctx(argv))


def test_converged_mask_per_subsystem():
    out = np.array([[1, 1]])
    ini = np.ones((1, 2, 2))
    fin = np.array([[[0.5, 2.0], [2.0, 0.5]]])  # sample 0: platform decays, arm grows; sample 1: the reverse
    ds = xr.Dataset(
        dict(outcome=(("g", "sample"), out), initial_error=(("g", "sample", "subsystem"), ini),
             final_error=(("g", "sample", "subsystem"), fin), rate=(("g", "sample", "subsystem"), np.ones((1, 2, 2)))),
    )  # fmt: skip
    assert C.converged_mask(ds).tolist() == [[False, False]]
    assert C.converged_mask(ds, subsystem=0).tolist() == [[True, False]]
    assert C.converged_mask(ds, subsystem=1).tolist() == [[False, True]]
    # a settled subsystem (final error <= tol) counts even when its tail rate is not positive (round-off floor)
    ds["final_error"][0, 0, 1] = 1e-13
    ds["rate"][0, 0, 1] = -0.5
    ds.attrs["summary_config"] = json.dumps({"tol": 1e-3})
    assert C.converged_mask(ds, subsystem=1).tolist() == [[True, True]]
    assert C.converged_mask(ds, "strict", subsystem=1).tolist() == [[False, False]]


def test_json_row_cleaning():
    from jaxmm.io import json_safe

    row = json_safe(dict(a=math.nan, b=[1.0, math.inf, np.float64(2.0)], c={"d": np.int64(3)}, e=np.bool_(True)))
    assert json.loads(json.dumps(row, allow_nan=False)) == dict(a=None, b=[1.0, None, 2.0], c={"d": 3}, e=True)


# --- the bracketing search on synthetic outcomes -------------------------------------------------------


def _counting(fn):
    calls = []

    def evaluate(g, k):
        calls.append((k, np.array(g)))
        return fn(np.asarray(g))

    return evaluate, calls


@pytest.mark.parametrize("threshold", [0.37, 0.5, 3.0, 0.012])
def test_bracket_search_monotone(threshold):
    ev, calls = _counting(lambda g: g > threshold)
    s = C.SearchSettings(points=5, rel_width=0.02)
    b = C.bracket_search(ev, 0.5, s)
    assert b.status == C.BRACKETED and b.monotone
    assert b.failing <= threshold < b.passing  # the threshold lies inside the bracket
    assert b.passing / b.failing - 1 <= 0.02 and b.width == pytest.approx(b.passing / b.failing - 1)
    assert all(len(g) == 5 for _, g in calls) and [k for k, _ in calls] == list(range(len(calls)))
    assert len(b.evaluations) == 5 * b.rounds == 5 * len(calls)
    # the round-0 grid spans bound/span..bound*span
    np.testing.assert_allclose(calls[0][1][[0, -1]], [0.05, 5.0])


def test_bracket_search_extends_down_then_bisects():
    ev, calls = _counting(lambda g: g > 1e-3)  # far below round 0 (0.05 .. 5): two extension rounds
    b = C.bracket_search(ev, 0.5, C.SearchSettings(points=4))
    assert b.status == C.BRACKETED and b.failing <= 1e-3 < b.passing
    lows = [g.min() for _, g in calls]
    assert lows[1] == pytest.approx(0.005) and lows[2] == pytest.approx(0.0005)  # a factor span per round


def test_bracket_search_extends_up():
    ev, _ = _counting(lambda g: g > 40.0)
    b = C.bracket_search(ev, 0.5, C.SearchSettings(points=4))
    assert b.status == C.BRACKETED and b.failing <= 40.0 < b.passing


def test_bracket_search_non_monotone():
    """A failing island above a passing region: the boundary is the top of the island, flagged non-monotone."""
    ev, _ = _counting(lambda g: (g > 0.1) & ~((g > 0.9) & (g < 1.3)))
    b = C.bracket_search(ev, 0.5, C.SearchSettings(points=7, rel_width=0.01))
    assert b.status == C.BRACKETED and not b.monotone
    assert b.failing < 1.3 <= b.passing and b.passing / b.failing - 1 <= 0.01


def test_bracket_search_never_fails_down_to_the_limit():
    ev, calls = _counting(lambda g: np.ones(g.shape, bool))
    b = C.bracket_search(ev, 2.0, C.SearchSettings(points=3, limit=1e-4))
    assert b.status == C.NO_FAILURE and b.failing is None
    assert b.passing == pytest.approx(2.0 * 1e-4) and b.lo_limit == pytest.approx(2e-4)
    assert min(g.min() for _, g in calls) == pytest.approx(2e-4)  # it stopped exactly at the limit
    assert math.isnan(b.width)


def test_bracket_search_never_passes_and_round_limit():
    ev, _ = _counting(lambda g: np.zeros(g.shape, bool))
    b = C.bracket_search(ev, 1.0, C.SearchSettings(points=3, limit=1e-3))
    assert b.status == C.NO_PASS and b.passing is None and b.failing == pytest.approx(1e3)
    ev, calls = _counting(lambda g: g > 0.7)
    b = C.bracket_search(ev, 0.5, C.SearchSettings(points=3, rel_width=1e-9, max_rounds=3))
    assert b.status == C.ROUNDS_EXHAUSTED and len(calls) == 3 and b.failing <= 0.7 < b.passing
    with pytest.raises(InputError, match="--limit"):
        C.SearchSettings(limit=0.5).check()
    with pytest.raises(InputError, match="--points"):
        C.bracket_search(ev, 0.5, C.SearchSettings(points=1))


# --- the horizon ----------------------------------------------------------------------------------------


def _slowest_rate_by_roots(k2, k3, v=1.0):
    """min(-Re r) over the roots of r^2 + k3 r + k2 v^2 (numpy.roots: an independent reference)."""
    return float(np.min(-np.roots([1.0, k3, k2 * v * v]).real))


@pytest.mark.parametrize("k3", [0.05, 0.3, 0.632, 1.0, 5.0, 40.0])
@pytest.mark.parametrize("system", ["nhh", "nhnh"])
def test_platform_rate_matches_the_closed_form_roots(system, k3):
    from jaxmm.systems.theory import slowest_root_rate

    want = _slowest_rate_by_roots(0.1, k3)  # paper k2 = 0.1, v = 1; complex roots below k3 = 0.632
    assert C.loop_rate(system, "k3", k3, "kinematic") == pytest.approx(want, rel=1e-9)
    assert C.loop_rate(system, "K1", k3, "kinematic") == pytest.approx(_slowest_rate_by_roots(0.1, 1.0), rel=1e-9)
    assert float(slowest_root_rate(k3, 1e-8)) == pytest.approx(_slowest_rate_by_roots(1e-8, k3), rel=1e-6)


def test_velocity_loop_rate():
    """At rest the (nh,h) platform's forward-speed error decays at K1 / (total mass): 1 / 13.5 kg (docs/model.md)."""
    import dataclasses

    from jaxmm import NHH, NHNH

    p = NHH.Params()
    mass = p.m_p + p.m1 + p.m2 + p.m3
    g = NHH.paper_gains()
    assert C.velocity_loop_rate("nhh", g, 0) == pytest.approx(g.K1 / mass, rel=1e-9)
    assert C.velocity_loop_rate("nhh", dataclasses.replace(g, K1=7.0), 0) == pytest.approx(7.0 / mass, rel=1e-9)
    arm = C.velocity_loop_rate("nhh", g, 1)  # the arm's, with the paper K2 = 0.01: proportional to K2
    assert C.velocity_loop_rate("nhh", dataclasses.replace(g, K2=0.03), 1) == pytest.approx(3 * arm, rel=1e-9)
    assert 0.006 < arm < 0.0075
    # dynamic mode: the slower of the ideal loop and the velocity loop behind it
    assert C.loop_rate("nhh", "K1", 0.05) == pytest.approx(0.05 / mass, rel=1e-9)
    assert C.loop_rate("nhh", "K1", 100.0) == pytest.approx(_slowest_rate_by_roots(0.1, 1.0), rel=1e-9)
    k2_rate = C.loop_rate("nhnh", "K2", 0.5)
    assert k2_rate == pytest.approx(C.velocity_loop_rate("nhnh", dataclasses.replace(NHNH.paper_gains(), K2=0.5), 1))
    assert k2_rate < 2.0 == C.loop_rate("nhnh", "K2", 0.5, "kinematic")


def test_horizon_rule():
    gains = np.geomspace(0.05, 5.0, 7)
    t, rate, at = C.choose_horizon("nhh", "k3", gains, mode="kinematic")
    want = min(_slowest_rate_by_roots(0.1, g) for g in gains)
    assert rate == pytest.approx(want) and at == 5.0 and t == pytest.approx(C.N_TIME_CONSTANTS / want)
    assert 0.0200 < rate < 0.0202  # the "about 0.02 1/s at k3 = 5"
    t, rate, _ = C.choose_horizon("nhnh", "Lambda", gains)  # the arm: Lambda's smallest eigenvalue
    assert rate == 0.05 and t == pytest.approx(60.0)
    assert C.choose_horizon("nhnh", "K2", [10.0, 100.0], mode="kinematic") == (C.T_MIN, 2.0, 10.0)  # 1.5 s: floor
    assert C.choose_horizon("nhh", "k3", [1e-4], mode="kinematic")[0] == C.T_MAX  # 60 000 s -> the cap
    (w,) = C.horizon_warnings("nhh", "k3", gains, 10.0, mode="kinematic")  # the 10 s horizon
    assert "0.0201 1/s at k3 = 5" in w and "time constant 49.8 s" in w and "7 of 7" in w
    assert C.horizon_warnings("nhh", "k3", gains, 150.0, mode="kinematic") == []
    # dynamic (nh,h) at the paper K2 = 0.01: the platform's velocity loop (K1 = 1) at 0.074 1/s bounds k3 <= 2
    assert C.loop_rate("nhh", "k3", 1.0) == pytest.approx(1 / 13.5, rel=1e-9)


def test_cli_defaults_mirror_the_study():
    """--help imports no NumPy, so the CLI repeats the search defaults: they must agree."""
    import dataclasses

    from jaxmm.cli import conditions as cli_conditions

    assert cli_conditions.SEARCH_DEFAULTS == dataclasses.asdict(C.SearchSettings())
    assert (cli_conditions.N_TIME_CONSTANTS, cli_conditions.T_MIN, cli_conditions.T_MAX) == (
        C.N_TIME_CONSTANTS, C.T_MIN, C.T_MAX)  # fmt: skip


def test_lyapunov_statements_are_counts():
    none = C.LyapunovCount(runs=42, with_increase=0, violating=0, other_only=0, satisfying=0, violating_runs=18,
                           by_condition={})  # fmt: skip
    assert none.statement("K2 > Kmax^2/2") == "no increase observed in 42 runs (18 of them violate K2 > Kmax^2/2)"
    some = C.LyapunovCount(runs=42, with_increase=5, violating=3, other_only=1, satisfying=1, violating_runs=18,
                           by_condition={})  # fmt: skip
    assert some.statement("k3 > 1/2") == ("increase in 5 of 42 runs: 3 violate k3 > 1/2, 1 violate another "
                                          "condition only, 1 satisfy every condition")  # fmt: skip


def test_lyapunov_count_from_stores():
    """Counts from the stores' lyapunov_increase_fraction and conditions_violated bits (k3 is bit 0, K2 bit 3)."""
    ds = xr.Dataset(dict(lyapunov_increase_fraction=(("g", "sample"), [[0.1, 0.0], [0.2, 0.0], [0.0, 0.3]]),
                         conditions_violated=(("g", "sample"), [[8, 8], [0, 1], [0, 9]])))  # fmt: skip
    got = C._lyapunov_count([ds], "nhnh", "K2")
    assert (got.runs, got.with_increase, got.violating, got.other_only, got.satisfying, got.violating_runs) == (
        6, 3, 2, 0, 1, 3)  # fmt: skip
    assert got.by_condition["K2 > Kmax^2/2"] == 2 and got.by_condition["k3 > 1/2"] == 1


def test_the_other_subsystems_failure_does_not_decide():
    """(nh,h) at the paper K2 winds the arm into a singular J whatever k3 is: a platform condition judges the
    platform's decay there; the arm's conditions, and every condition after a blow-up, still fail."""
    from jaxmm import outcomes as O

    out = np.array([[O.SINGULAR, O.LEFT_FRENET, O.LEFT_FRENET, O.DIVERGED, O.UNRESOLVED]])
    flags = np.array([[O.FLAG_SINGULAR, O.FLAG_FRENET_ARM, O.FLAG_FRENET_PLATFORM | O.FLAG_FRENET_ARM, 0, 0]])
    dims3 = ("g", "sample", "subsystem")
    ds = xr.Dataset(dict(outcome=(("g", "sample"), out), flags=(("g", "sample"), flags),
                         initial_error=(dims3, np.ones((1, 5, 2))), final_error=(dims3, np.full((1, 5, 2), 0.5)),
                         rate=(dims3, np.ones((1, 5, 2)))))  # fmt: skip
    assert C.converged_mask(ds, subsystem=0).tolist() == [[True, True, False, False, False]]
    assert C.converged_mask(ds, subsystem=1).tolist() == [[False] * 5]
    assert C.converged_mask(ds).tolist() == [[False] * 5]
    assert C.converged_mask(ds, "strict", subsystem=0).tolist() == [[False] * 5]
    ds["final_error"][0, 0, 0] = np.nan  # a non-finite platform error never passes
    assert not C.converged_mask(ds, subsystem=0)[0, 0]
