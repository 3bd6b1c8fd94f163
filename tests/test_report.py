"""The sweep report: its numbers on hand-made Datasets, and the files on one tiny real sweep."""

import base64
import html.parser
import itertools
import json
import math
import re

import numpy as np
import pytest
import xarray as xr

from jaxmm.report import maps as M
from jaxmm.report import render as R
from jaxmm.studies.sweep.store import dim_name
from jaxmm.systems.theory import bit_texts

OUTCOMES = ["converged", "not converged in time", "diverged", "left Frenet validity", "singular K_l/J",
            "numerically unresolved"]  # fmt: skip
TAU = {"nhnh": ["tau_R", "tau_L", "tau_1", "tau_w"], "nhh": ["tau_R", "tau_L", "tau_1", "f_2", "tau_3"]}


def synth(grid=None, samples=None, *, system="nhnh", seed=0, p_converged=0.6):
    """A Dataset laid out like jaxmm.studies.sweep.store.open_results (random metrics, no simulation).

    ``grid``: {key: (values, scale)}; ``samples``: {key: values along "sample"}. Named as the store names
    them: ``gains.k3`` -> dimension ``gains_k3`` with the key as its ``key`` attribute.
    """
    grid = {dim_name(k): (v, sc, k) for k, (v, sc) in (grid or {}).items()}
    samples = {dim_name(k): (v, k) for k, v in samples.items()} if samples else None
    rng = np.random.default_rng(seed)
    dims = list(grid) + (["sample"] if samples else [])
    n_s = len(next(iter(samples.values()))[0]) if samples else 0
    shape = tuple(len(v) for v, _, _ in grid.values()) + ((n_s,) if samples else ())
    tau = TAU[system]
    sub = lambda: ((*dims, "subsystem"), rng.random((*shape, 2)))
    outcome = np.where(rng.random(shape) < p_converged, 0, rng.integers(1, 6, shape)).astype(np.int32)
    data = dict(
        initial_error=sub(), final_error=sub(), peak_error=sub(), settling_time=sub(),
        rate=((*dims, "subsystem"), rng.uniform(-0.5, 3.0, (*shape, 2))),
        outcome=(dims, outcome), flags=(dims, np.zeros(shape, np.int32)),
        lyapunov_increase_fraction=(dims, rng.random(shape)), lyapunov_peak_increase=(dims, rng.random(shape)),
        lyapunov0=(dims, rng.uniform(0, 10, shape)), max_lam_dt=(dims, rng.random(shape)),
        max_kl_norm=(dims, rng.uniform(1, 4, shape)), min_rcond=(dims, rng.random(shape)),
        min_margin_platform=(dims, rng.random(shape)), min_margin_arm=(dims, rng.random(shape)),
        peak_tau=((*dims, "tau"), rng.uniform(1, 100, (*shape, len(tau)))),
        conditions_violated=(dims, np.zeros(shape, np.int32)),
    )  # fmt: skip
    coords = {k: np.asarray(v, float) for k, (v, _, _) in grid.items()}
    coords.update(subsystem=["platform", "arm"], tau=tau)
    if samples:
        coords["sample"] = np.arange(n_s)
        coords.update({k: ("sample", np.asarray(v, float), dict(key=key)) for k, (v, key) in samples.items()})
    attrs = dict(spec_toml=f'description = "synthetic"\n[sweep]\nsystem = "{system}"\n', description="synthetic",
                 system=system, mode="dynamic", t_final=1.0, dt_used=1e-3, precision="float64",
                 coriolis="christoffel", correction=1, outcome_names=json.dumps(OUTCOMES),
                 summary_config=json.dumps(dict(tol=1e-3)), provenance=json.dumps(dict(jaxmm="0", git_revision="x")),
                 complete=1)  # fmt: skip
    ds = xr.Dataset(data, coords=coords, attrs=attrs)
    ds["conditions_violated"].attrs["condition_texts"] = json.dumps(bit_texts(system))
    for k, (_, scale, key) in grid.items():
        ds[k].attrs.update(scale=scale, relative=0, key=key)
    return ds


# --- numbers ------------------------------------------------------------------------------------
def brute_front(rate, torque):
    ok = [i for i in range(len(rate)) if np.isfinite(rate[i]) and np.isfinite(torque[i])]
    out = set()
    for i in ok:
        dominated = any(rate[j] >= rate[i] and torque[j] <= torque[i] and (rate[j] > rate[i] or torque[j] < torque[i])
                        for j in ok)  # fmt: skip
        if not dominated:
            out.add(i)
    return out


@pytest.mark.parametrize("seed", range(8))
def test_pareto_front_is_the_brute_force_non_dominated_set(seed):
    rng = np.random.default_rng(seed)
    n = 60
    rate = np.round(rng.uniform(0, 3, n), 1)  # coarse values: ties and exact duplicates
    torque = np.round(rng.uniform(0, 50, n) / 5) * 5
    rate[rng.random(n) < 0.1] = np.nan
    torque[rng.random(n) < 0.05] = np.inf
    front = M.pareto_front(rate, torque)
    assert set(front.tolist()) == brute_front(rate, torque)
    assert len(front) == len(set(front.tolist()))
    assert np.all(np.diff(torque[front]) >= 0)  # ordered by torque
    assert np.all(np.diff(rate[front]) >= 0)  # and so by rate


def test_pareto_front_hand_case():
    rate = np.array([1.0, 2.0, 2.0, 0.5, 3.0, 3.0, np.nan])
    torque = np.array([1.0, 2.0, 5.0, 0.5, 4.0, 4.0, 0.1])
    assert set(M.pareto_front(rate, torque).tolist()) == {0, 1, 3, 4, 5}


def test_wilson_interval_matches_hand_computation():
    k, n, z = 7, 20, 1.959963984540054
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    lo, hi = M.wilson_interval(k, n)
    assert lo == pytest.approx(centre - half, abs=1e-12) and hi == pytest.approx(centre + half, abs=1e-12)
    assert (lo, hi) == pytest.approx((0.18119182410108206, 0.5671457233147638), abs=1e-12)
    lo0, hi0 = M.wilson_interval(0, 10)
    assert lo0 == pytest.approx(0.0, abs=1e-12) and hi0 == pytest.approx(z * z / (10 + z * z), rel=1e-12)
    assert all(math.isnan(v) for v in M.wilson_interval(0, 0))


def test_lyapunov_level_set_on_hand_made_data():
    v0 = np.array([1.0, 2.0, 3.0, 4.0, 5.0, np.nan, 2.5])
    conv = np.array([True, True, False, True, False, False, True])
    c_star, inside = M.lyapunov_level(v0, conv)
    assert c_star == 3.0 and inside == 3  # V0 = 1, 2, 2.5 (all converged); the NaN sample takes no part
    assert M.lyapunov_level(v0, np.ones(7, bool)) == (math.inf, 6)
    assert M.lyapunov_level([4.0, 1.0], [True, False]) == (1.0, 0)


def test_roa_rows_per_grid_point_and_pooled():
    ds = synth({"gains.k3": ([0.5, 1.0], "list")}, {"init.l": np.linspace(-1, 1, 5)})
    ds["outcome"][:] = np.array([[0, 0, 1, 0, 0], [0, 0, 0, 0, 0]], np.int32)
    ds["lyapunov0"][:] = np.array([[1.0, 2.0, 3.0, 4.0, 0.5], [1, 2, 3, 4, 5]])
    rows, _ = M.roa_rows(ds)
    assert len(rows) == 3 and rows[-1]["coords"] is None
    a, b, pooled = rows
    assert (a["k"], a["n"], a["c_star"], a["n_inside"]) == (4, 5, 3.0, 3)
    assert (b["k"], b["n"], b["c_star"], b["n_inside"]) == (5, 5, math.inf, 5)
    assert (pooled["k"], pooled["n"]) == (9, 10)
    assert (a["low"], a["high"]) == pytest.approx(M.wilson_interval(4, 5))
    assert M.roa_rows(synth({"gains.k3": ([1.0], "list")}))[0] == []


def test_outcome_fractions_sum_to_one_and_match_counts():
    ds = synth({"x0.th1": (np.linspace(-1, 1, 7), "lin"), "x0.th2": (np.linspace(0, 2, 5), "lin")}, seed=3)
    codes = ds["outcome"].values.copy()
    codes[0, 0] = -1  # an unknown code is counted, not dropped
    rows = M.outcome_fractions(codes, OUTCOMES)
    assert [r["name"] for r in rows[:6]] == OUTCOMES and rows[-1]["name"] == "unknown (code -1)"
    assert sum(r["fraction"] for r in rows) == pytest.approx(1.0)
    assert sum(r["count"] for r in rows) == codes.size
    for r in rows:
        assert r["count"] == np.sum(codes == r["code"])
        assert r["fraction"] == pytest.approx(r["count"] / codes.size)


def test_best_rows_pick_the_known_best_converged_run():
    ds = synth({"gains.K2": ([1.0, 10.0, 100.0], "log"), "gains.k3": ([0.3, 1.0, 3.0], "list")})
    ds["outcome"][:] = 0
    ds["outcome"][0, 0] = 2  # this run has the best numbers but did not converge
    rate = np.full((3, 3, 2), 1.0)
    rate[0, 0] = 50.0
    rate[2, 1] = [9.0, 7.0]  # slower subsystem: 7
    rate[1, 2] = [np.nan, 6.0]  # NaN subsystem (below the fit floor) is ignored: 6
    ds["rate"][:] = rate
    settle = np.full((3, 3, 2), 5.0)
    settle[0, 0] = 0.01
    settle[0, 2] = [0.5, 0.7]  # later subsystem: 0.7
    ds["settling_time"][:] = settle
    tau = np.full((3, 3, 4), 10.0)
    tau[0, 0] = 0.1
    tau[1, 0] = [2.0, 3.0, 1.0, 0.5]  # max over tau: 3
    ds["peak_tau"][:] = tau
    coords, values = M.flatten(M.unit_metrics(ds), ds)
    best = {b["metric"]: b for b in M.best_rows(coords, values)}
    r, s, t = best["max convergence rate"], best["min settling time"], best["min peak torque"]
    assert r["value"] == 7.0 and r["coords"] == {"gains_K2": 100.0, "gains_k3": 1.0}
    assert s["value"] == 0.7 and s["coords"] == {"gains_K2": 1.0, "gains_k3": 3.0}
    assert t["value"] == 3.0 and t["coords"] == {"gains_K2": 10.0, "gains_k3": 0.3}
    ds["outcome"][:] = 1
    coords, values = M.flatten(M.unit_metrics(ds), ds)
    assert all(b["index"] is None for b in M.best_rows(coords, values))


def test_best_rows_with_samples_rank_grid_points_by_their_worst_sample():
    ds = synth({"gains.K2": ([1.0, 10.0], "log")}, {"init.l": [0.1, 0.2, 0.3]})
    ds["outcome"][:] = 0
    ds["rate"][:] = np.array([[5.0, 5.0, 0.1], [1.0, 1.0, 1.0]])[..., None]
    coords, values = M.flatten(M.unit_metrics(ds), ds)
    assert list(coords) == ["gains_K2"] and values["rate"].tolist() == [0.1, 1.0]
    best = M.best_rows(coords, values)[0]
    assert best["coords"] == {"gains_K2": 10.0} and best["value"] == 1.0
    # pure Monte-Carlo: one unit per sample, with the sampled values as coordinates
    mc = synth(None, {"init.l": [0.1, 0.2, 0.3]})
    mc["outcome"][:] = 0
    mc["rate"][:] = np.array([1.0, 4.0, 2.0])[:, None]
    coords, values = M.flatten(M.unit_metrics(mc), mc)
    best = M.best_rows(coords, values)[0]
    assert best["coords"] == {"sample": 1, "init_l": 0.2}


def test_theoretical_boundaries():
    assert M.boundaries("gains.k3", "nhh")[0][0] == 0.5
    assert M.boundaries("gains.K1", "nhnh")[0][0] == 0.5
    assert M.boundaries("gains.K1", "nhnh", "kinematic") == []
    assert M.boundaries("gains.Lambda_2", "nhnh")[0][0] == 0.5
    ((v, label),) = M.boundaries("gains.K2", "nhnh", k_max=4.0)
    assert v == 8.0 and "empirical Kmax" in label
    assert M.boundaries("gains.K2", "nhh", k_max=4.0) == []  # Theorem 1 has no K2 condition
    assert M.boundaries("gains.K2", "nhnh") == []  # no Kmax known
    assert M.boundaries("init.l", "nhnh") == []
    assert M.boundaries("gains.k3", "nhnh", baseline=2.0)[0][0] == 0.25  # relative axis: a factor of the baseline


# --- layouts: draw what applies, never crash ------------------------------------------------------
def _render(ds):
    rep = R.build(ds)
    png = {f.name: R._png_bytes(f.fig) for f in rep.figures}
    return rep, R.to_html(rep, png), R.to_markdown(rep)


def test_single_axis_sweep():
    rep, page, md = _render(synth({"gains.k3": (np.geomspace(0.1, 10, 6), "log")}, system="nhh"))
    assert [f.name for f in rep.figures] == ["outcomes.png", "line_gains_k3.png", "pareto.png"]
    text = " ".join(rep.skipped)
    assert "ROA grid map" in text and "Monte-Carlo" in text and "rate heatmap" in text
    assert "k3 = 1/2" in rep.figures[1].caption or "k3 = 1/2" in _labels(rep.figures[1].fig)


def _labels(fig):
    return " ".join(t.get_text() for leg in fig.legends for t in leg.get_texts())


def test_pure_monte_carlo_sweep_with_one_key():
    rep, page, md = _render(synth(None, {"init.theta_err": np.linspace(-3, 3, 30)}))
    assert [f.name for f in rep.figures] == ["outcomes.png", "roa_samples.png", "pareto.png"]
    assert "line plots" in " ".join(rep.skipped)
    assert "95 % Wilson interval" in rep.figures[1].caption


def test_three_grid_axes_facet_and_say_so():
    ds = synth({"x0.th1": (np.linspace(-1, 1, 4), "lin"), "x0.th2": (np.linspace(0.2, 2, 3), "lin"),
                "gains.k3": (np.linspace(0.1, 3, 8), "lin")}, {"gains.K2": [1.0, 50.0]})  # fmt: skip
    rep, page, md = _render(ds)
    names = [f.name for f in rep.figures]
    assert names[:5] == ["outcomes.png", "roa_map.png", "roa_samples.png", "rate_map_platform.png",
                         "rate_map_arm.png"]  # fmt: skip
    assert {"line_x0_th1.png", "line_x0_th2.png", "line_gains_k3.png"} <= set(names)
    roa = rep.figures[1]
    assert "first 6 of 8 values of gains.k3" in roa.caption
    assert len([a for a in roa.fig.axes if a.get_visible()]) == 6
    rate = rep.figures[3]  # only one gain grid axis: drawn over the first two grid axes, and said so
    assert "x0.th1 x x0.th2" in rate.title and "gain axes" in " ".join(rep.skipped)
    samples = rep.figures[2]
    assert "gains.K2" in samples.fig.axes[0].get_xlabel()  # the sampled keys span the scatter
    assert "x0.th2 fixed at its first value" in samples.caption


def test_unsorted_and_single_valued_axes():
    ds = synth({"gains.K1": ([3.0, 1.0, 0.3], "list"), "init.l": ([0.0], "lin")}, system="nhh")
    ds["outcome"][:] = 0
    ds["rate"][:] = np.array([3.0, 1.0, 0.3])[:, None, None]
    rep, page, md = _render(ds)
    assert [f.name for f in rep.figures][:4] == ["outcomes.png", "rate_map_platform.png", "rate_map_arm.png",
                                                 "line_gains_K1.png"]  # fmt: skip
    line = rep.figures[3].fig.axes[0].get_lines()[0]
    assert line.get_xdata().tolist() == [0.3, 1.0, 3.0] and line.get_ydata().tolist() == [0.3, 1.0, 3.0]


def test_rate_map_draws_the_empirical_kmax_boundary():
    ds = synth({"gains.K2": (np.geomspace(1, 1000, 5), "log"), "gains.k3": (np.array([0.3, 1.0, 3.0]), "list")})
    ds["max_kl_norm"][:] = 2.0
    ds["outcome"][:] = 0
    ds["max_kl_norm"][0, 0] = 6.0  # Kmax = 6: K2 = 18
    ds["outcome"][1, 1] = 5
    ds["max_kl_norm"][1, 1] = 50.0  # a numerically unresolved run's K_l takes no part
    item = M.rate_map(ds, "gains_K2", "gains_k3", M.kmax(ds), {})
    ax = item.fig.axes[0]
    assert ax.get_xscale() == "log" and ax.get_yscale() == "log"  # list of positives over a factor 10
    xs = [ln.get_xdata()[0] for ln in ax.get_lines() if len(set(ln.get_xdata())) == 1]
    ys = [ln.get_ydata()[0] for ln in ax.get_lines() if len(set(ln.get_ydata())) == 1]
    assert 18.0 in xs and 0.5 in ys
    assert "empirical Kmax = 6" in _labels(item.fig)


def test_relative_axis_boundary_is_a_factor_of_the_baseline():
    ds = synth({"gains.k3": ([0.25, 1.0, 4.0], "list"), "gains.K1": ([0.001, 1.0], "list")})
    # the store records each relative axis's baseline on its coordinate (test_sweep checks it does)
    ds["gains_k3"].attrs.update(relative=1, baseline=2.0)
    ds["gains_K1"].attrs.update(relative=1, baseline=100.0)
    base = M.baseline_values(ds)
    assert base == {"gains_k3": 2.0, "gains_K1": 100.0}
    ((v, label),) = M.axis_boundaries(ds, "gains_k3", math.nan, base)[0]
    assert v == 0.25 and "factor of the baseline 2" in label
    assert M.axis_boundaries(ds, "gains_K1", math.nan, base)[0][0][0] == pytest.approx(0.005)
    bounds, notes = M.axis_boundaries(ds, "gains_k3", math.nan, {})  # baseline unknown: say so, draw nothing
    assert bounds == [] and "baseline is unknown" in notes[0]


def test_kinematic_sweep_has_no_torque_ranking():
    ds = synth({"gains.k3": ([0.3, 1.0, 3.0], "list"), "gains.Lambda_1": ([0.2, 1.0, 5.0], "log")})
    ds.attrs["mode"] = "kinematic"
    ds["peak_tau"][:] = 0.0
    ds["outcome"][:] = 0
    rep = R.build(ds)
    assert "pareto.png" not in [f.name for f in rep.figures]
    assert "kinematic" in " ".join(rep.skipped)
    best = next(b.content for b in rep.blocks if b.kind == "table" and b.content.header[0] == "metric")
    assert best.rows[2][1].startswith("n/a") and best.rows[0][1] != "none converged"


# --- one tiny real sweep --------------------------------------------------------------------------
SPEC = """description = "report test: tiny gain map with Monte-Carlo offsets"
[sweep]
system = "nhnh"
t_final = 0.3
chunk_size = 8
[summary]
tol = 2.0
[[axis]]
key = "gains.K2"
log = [1.0, 100.0, 2]
[[axis]]
key = "gains.k3"
values = [0.3, 1.0]
[montecarlo]
samples = 2
[montecarlo.box]
"init.l" = [-0.5, 0.5]
"""


@pytest.fixture(scope="module")
def real_report(tmp_path_factory):
    from jaxmm.studies.sweep import parse_spec
    from jaxmm.studies.sweep.run import run_sweep

    out = tmp_path_factory.mktemp("sweep") / "out"
    from jaxmm.studies.sweep.store import open_results

    run_sweep(parse_spec(SPEC, "report_test.toml"), out, progress=False)
    return out, R.render_report(open_results(out), out)


VOID = {"meta", "img", "br", "hr", "link", "input", "col", "area", "base", "wbr", "source"}


class StrictParser(html.parser.HTMLParser):
    """Balanced tags, and what the checks need: images, figure ids, the figure index's links."""

    def __init__(self):
        super().__init__()
        self.stack, self.errors, self.imgs, self.figure_ids, self.index = [], [], [], [], []
        self.in_index = False

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.imgs.append(a.get("src", ""))
        if tag == "figure":
            self.figure_ids.append(a.get("id"))
        if tag == "nav" and a.get("id") == "figure-index":
            self.in_index = True
        if tag == "a" and self.in_index:
            self.index.append(a.get("href"))
        if tag not in VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag):
        if tag in VOID:
            return
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"unexpected </{tag}> (open: {self.stack[-3:]})")
            return
        self.stack.pop()
        if tag == "nav":
            self.in_index = False


def test_real_sweep_report_html(real_report):
    out, res = real_report
    rep = out / "report"
    page = (rep / "report.html").read_text()
    p = StrictParser()
    p.feed(page)
    p.close()
    assert not p.errors and p.stack == []
    assert res["figures"] and len(p.imgs) == len(res["figures"])
    for src in p.imgs:
        assert src.startswith("data:image/png;base64,")
        assert base64.b64decode(src.split(",", 1)[1], validate=True)[:8] == b"\x89PNG\r\n\x1a\n"
    ids = [R.figure_anchor(f["name"]) for f in res["figures"]]
    assert len(set(ids)) == len(ids)
    assert p.index == [f"#{i}" for i in ids]  # the index lists every figure, and no more
    assert p.figure_ids == ids
    assert not re.search(r"""(src|href)=["'](?!data:|#)""", page)  # self-contained
    for must in ("Pareto", "Best gains", "Wilson", "gains.K2", "git_revision", "dt used", "log = [1.0, 100.0, 2]"):
        assert must in page


def test_real_sweep_report_markdown(real_report):
    out, res = real_report
    rep = out / "report"
    md = (rep / "report.md").read_text()
    head, _, rest = md.partition(R.INDEX_BEGIN)
    index, _, body = rest.partition(R.INDEX_END)
    listed = re.findall(r"\]\(([^)]+)\)", index)
    images = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", body)
    assert listed == images == [f["name"] for f in res["figures"]]
    assert {"outcomes.png", "roa_samples.png", "rate_map_platform.png", "rate_map_arm.png", "pareto.png"} <= set(listed)
    for name in images:
        assert (rep / name).is_file() and (rep / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert SPEC.strip() in md  # the sweep file verbatim
    for f in res["figures"]:
        assert f["path"] == str(rep / f["name"])


def test_tables_of_the_real_report_agree_with_the_data(real_report):
    from jaxmm.studies.sweep.store import open_results

    out, _ = real_report
    ds = open_results(out)
    rep = R.build(ds)
    tables = {b.content.caption.split(":")[0].split(".")[0]: b.content for b in rep.blocks if b.kind == "table"}
    outcome_table = tables["Fraction of rollouts per outcome class"]
    assert sum(int(r[1]) for r in outcome_table.rows[:-1]) == ds["outcome"].size == 8
    coords, values = M.flatten(M.unit_metrics(ds), ds)
    front = M.pareto_front(np.where(values["converged"], values["rate"], np.nan), values["torque"])
    pareto = next(t for t in tables.values() if t.caption.startswith("Non-dominated"))
    assert len(pareto.rows) == len(front) > 0
    cells = list(itertools.chain.from_iterable(pareto.rows))
    assert M.fmt(values["rate"][front[0]]) in cells


def test_violated_conditions_names_each_broken_sufficient_condition():
    import dataclasses

    import jaxmm
    from jaxmm.systems.theory import bit_texts, violated, violation_bits

    g = jaxmm.NHNH.paper_gains()  # k3 = 1, K1 = K2 = 100, Lambda = 2 I: all of Theorem 2 holds for Kmax = 3.26
    assert violated("nhnh", "dynamic", g, 3.2649191) == []
    bad = dataclasses.replace(g, k3=0.4, K1=0.5, K2=5.0, Lambda=np.diag([0.4, 3.0]))
    got = violated("nhnh", "dynamic", bad, 3.2649191)  # Kmax^2/2 = 5.33 > K2 = 5
    assert got[:3] == ["k3 > 1/2", "K1 > 1/2", "Lambda > I/2"] and got[3].startswith("K2 > Kmax^2/2 (Kmax^2/2 = 5.33")
    assert violated("nhnh", "kinematic", bad, 3.26) == ["k3 > 1/2", "Lambda > I/2"]  # no K loop
    h = dataclasses.replace(jaxmm.NHH.paper_gains(), K1=0.3)
    assert violated("nhh", "dynamic", h, np.nan) == ["K1 > 1/2"]
    # the per-rollout bitmask the store keeps, for a batch of two gain sets
    both = jaxmm.stack([g, bad])
    bits = violation_bits("nhnh", "dynamic", both, np.array([3.2649191, 3.2649191]))
    assert bits[0] == 0 and [t for i, t in enumerate(bit_texts("nhnh")) if bits[1] & (1 << i)] == [
        "k3 > 1/2",
        "K1 > 1/2",
        "Lambda > I/2",
        "K2 > Kmax^2/2",
    ]
    unknown = np.array([np.nan, np.nan])  # Kmax unknown: K2 not judged
    assert violation_bits("nhnh", "dynamic", both, unknown)[1] == 0b0111
    assert violation_bits("nhnh", "kinematic", both, np.array([3.3, 3.3]))[1] == 0b0101


# --- what a reader concludes: honest colour scales, reasons for blanks, separate rates -------------------------
def _rate_grid(rates_platform, rates_arm=None):
    """A 3 x 3 gain grid (k2 x k3, dynamic nhnh) with given platform and arm rates, all converged."""
    ds = synth({"gains.k2": (np.geomspace(0.01, 1.0, 3), "log"), "gains.k3": (np.geomspace(0.25, 4.0, 3), "log")})
    ds["outcome"][:] = 0
    ds["rate"][..., 0] = rates_platform
    ds["rate"][..., 1] = 2.0 if rates_arm is None else rates_arm
    ds["initial_error"][:] = 1.0
    ds["final_error"][:] = 1e-4
    return ds


def _has_colorbar(fig):
    return any(ax.get_label() == "<colorbar>" for ax in fig.axes)


def test_uniform_rate_map_is_said_in_words():
    """0.1127 +- 1e-6 everywhere (the roa_platform_line case) is one number, not a colour pattern."""
    noise = np.random.default_rng(0).uniform(-1e-6, 1e-6, (3, 3))
    item = M.rate_map(_rate_grid(0.1127 + noise), "gains_k2", "gains_k3", math.nan, {}, subsystem="platform")
    assert item.fig.axes[0].get_title() == "0.1127 1/s everywhere (spread < 1e-05)"
    assert not _has_colorbar(item.fig) and "no colour scale" in item.caption
    varied = M.rate_map(_rate_grid(np.linspace(0.1, 0.9, 9).reshape(3, 3)), "gains_k2", "gains_k3", math.nan, {},
                        subsystem="platform")  # fmt: skip
    assert _has_colorbar(varied.fig) and "everywhere" not in varied.caption
    cb = next(ax for ax in varied.fig.axes if ax.get_label() == "<colorbar>")
    varied.fig.canvas.draw()
    assert cb.yaxis.get_offset_text().get_text() == ""  # no "1e-6+1.127e-1" offset label
    assert M.uniform_value([1.0, 1.0 + 2e-3]) is None
    assert M.uniform_value([1.0, 1.0 + 5e-4]) == pytest.approx((1.00025, 5e-4))


def test_platform_and_arm_rates_are_mapped_apart():
    """A sweep over platform gains whose arm is slower: the slower rate is flat, the platform's is not."""
    plat = np.linspace(0.05, 0.9, 9).reshape(3, 3)
    ds = _rate_grid(plat, rates_arm=0.01)
    rep = R.build(ds)
    names = [f.name for f in rep.figures]
    assert "rate_map_platform.png" in names and "rate_map_arm.png" in names and "rate_map.png" not in names
    m = M.run_metrics(ds)
    np.testing.assert_array_equal(m["rate_platform"].values, plat)
    np.testing.assert_array_equal(m["rate_arm"].values, np.full((3, 3), 0.01))
    np.testing.assert_array_equal(m["rate"].values, np.full((3, 3), 0.01))  # the slower: what hid the platform
    line = next(f for f in rep.figures if f.name == "line_gains_k2.png")
    labels = [ln.get_label() for ln in line.fig.axes[0].get_lines()]
    assert "platform median" in labels and "arm median" in labels


def test_cells_without_a_rate_say_why():
    ds = _rate_grid(np.full((3, 3), 0.3), rates_arm=np.nan)
    ds["initial_error"][0, 0, 0] = 0.0  # started on the path
    ds["rate"][0, 0, 0] = np.nan
    ds["final_error"][..., 1] = 1e-14  # the arm at the floor before the tail
    ds["final_error"][2, 2, 1] = 1e-3  # ... except one, whose rate is NaN for another reason
    np.testing.assert_array_equal(M.no_rate_reason(ds, "platform"), [[0, -1, -1], [-1, -1, -1], [-1, -1, -1]])
    arm = M.no_rate_reason(ds, "arm")
    assert arm[2, 2] == 2 and np.all(np.delete(arm.ravel(), 8) == 1)
    item = M.rate_map(ds, "gains_k2", "gains_k3", math.nan, {}, subsystem="arm")
    assert "reached the floor before the tail" in _labels(item.fig) and "no rate fitted" in _labels(item.fig)
    assert "no rate in any cell" in " ".join(t.get_text() for t in item.fig.axes[0].texts)
    plat = M.rate_map(ds, "gains_k2", "gains_k3", math.nan, {}, subsystem="platform")
    assert "started on the path" in _labels(plat.fig)
    assert "on path" in [t.get_text() for t in plat.fig.axes[0].texts]


def test_log_axis_tick_labels_do_not_overlap():
    """The rates map of rates_samson_k2_k3.toml: 9 log-spaced k2 values between 0.01 and 1."""
    ds = synth({"gains.k2": (np.geomspace(0.01, 1.0, 9), "log"), "gains.k3": (np.geomspace(0.25, 4.0, 9), "log")})
    item = M.rate_map(ds, "gains_k2", "gains_k3", math.nan, {}, subsystem="platform")
    fig, ax = item.fig, item.fig.axes[0]
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    boxes = [t.get_window_extent(r) for t in ax.get_xticklabels() if t.get_text() and t.get_visible()]
    assert len(boxes) >= 3
    assert all(a.x1 < b.x0 for a, b in zip(boxes, boxes[1:], strict=False))  # left to right, no overlap
    assert ax.get_xticklabels()[0].get_text() == "0.01"  # the first swept value keeps its label


def test_boundary_at_the_edge_of_the_swept_range_has_no_legend_entry():
    """Lambda = 1, 2, 4: the boundary 1/2 lies below the swept values; the note says so and no legend names it."""
    ds = synth({"gains.k2": (np.geomspace(0.05, 1.0, 4), "log"), "gains.Lambda": ([1.0, 2.0, 4.0], "list")})
    item = M.rate_map(ds, "gains_k2", "gains_Lambda", math.nan, {}, subsystem="arm")
    assert "Lambda = 1/2" not in _labels(item.fig)
    assert "outside the swept range (not drawn): Lambda = 1/2" in item.caption
    inside = synth({"gains.k2": (np.geomspace(0.05, 1.0, 4), "log"), "gains.Lambda": ([0.2, 1.0, 4.0], "list")})
    assert "Lambda = 1/2" in _labels(M.rate_map(inside, "gains_k2", "gains_Lambda", math.nan, {}).fig)


def test_report_text_fixes():
    ds = synth({"gains.k2": (np.geomspace(0.05, 1.0, 4), "log"), "gains.Lambda": ([1.0, 2.0, 4.0], "list")})
    ds.attrs["mode"] = "kinematic"
    ds["outcome"][:] = 0
    rep, page, md = _render(ds)
    assert "What was swept" not in md and "&gt;" not in md and "Lambda > I/2" in md
    heads = [b.content for b in rep.blocks if b.kind == "h2"]
    assert "Region of attraction" not in heads  # no initial-condition axes, no samples: no empty heading
    best = next(b.content for b in rep.blocks if b.kind == "table" and b.content.header[0] == "metric")
    assert all(row[-1] == "n/a" for row in best.rows[:2])  # no "peak input 0" in kinematic mode
    assert R._md_text("a <b>tag</b> and K2 > 1") == "a &lt;b>tag&lt;/b> and K2 > 1"
    with_ic = synth({"init.l": (np.linspace(-1, 1, 3), "lin"), "init.theta_err": (np.linspace(-1, 1, 3), "lin")})
    assert "Region of attraction" in [b.content for b in R.build(with_ic).blocks if b.kind == "h2"]


def test_representative_runs_pick_best_worst_and_both_sides_of_a_boundary():
    ds = synth({"gains.K2": ([1.0, 10.0, 100.0], "log"), "gains.k3": ([0.3, 1.0, 3.0], "list")})
    ds["outcome"][:] = np.array([[1, 2, 0], [1, 0, 0], [1, 0, 0]])  # converged from k3 = 1 on, but (1, 1.0)
    ds["rate"][..., 0] = np.array([[0.1, 0.1, 0.5], [0.1, 0.7, 0.2], [0.1, 0.3, 0.4]])
    ds["rate"][..., 1] = 5.0
    ds["initial_error"][:] = 1.0
    ds["final_error"][:] = 0.5
    ds["final_error"][0, 1] = 40.0  # the diverged run: the worst
    picks = {p["name"]: p for p in M.representative_runs(ds)}
    assert picks["best"]["at"] == {"gains.K2": 10.0, "gains.k3": 1.0}
    assert picks["worst"]["at"] == {"gains.K2": 1.0, "gains.k3": 1.0}
    a, b = picks["boundary_not_converged"], picks["boundary_converged"]
    pa, pb = a["pos"], b["pos"]
    moved = [d for d in pa if pa[d] != pb[d]]
    assert len(moved) == 1 and abs(pa[moved[0]] - pb[moved[0]]) == 1  # neighbours along one grid axis
    assert (
        ds["outcome"].values[pa["gains_K2"], pa["gains_k3"]]
        != 0
        == ds["outcome"].values[pb["gains_K2"], pb["gains_k3"]]
    )
    mc = synth({"gains.K2": ([1.0, 10.0], "log")}, {"init.l": [0.1, 0.2]})
    assert all("sample" in p["at"] for p in M.representative_runs(mc))
    ds["outcome"][:] = 5  # numerically unresolved everywhere: nothing worth re-running
    assert M.representative_runs(ds) == []


def test_report_embeds_re_run_rollouts(tmp_path):
    ds = synth({"gains.K2": ([1.0, 10.0, 100.0], "log"), "gains.k3": ([0.3, 1.0, 3.0], "list")})
    picks = M.representative_runs(ds)
    png = R._png_bytes(M.outcome_bars(ds).fig)
    done = [dict(name=p["name"], dir=f"x/{p['name']}", path=f"rollouts/{p['name']}/errors.png", png=png,
                 summary="converged") for p in picks]  # fmt: skip
    rep = R.build(ds, done, "out/sw")
    rolls = [f for f in rep.figures if f.name.startswith("rollouts/")]
    assert [f.name for f in rolls] == [d["path"] for d in done] and all(f.png == png for f in rolls)
    assert "jaxmm inspect out/sw --at gains.K2=" in rolls[0].caption
    page = R.to_html(rep, {f.name: f.png if f.fig is None else b"" for f in rep.figures})
    assert page.count("data:image/png;base64,") == len(rep.figures)
    listed = R.build(ds)  # not re-run: the commands are listed instead
    assert not [f for f in listed.figures if f.name.startswith("rollouts/")]
    assert any(b.kind == "p" and "Re-run it with: jaxmm inspect DIR" in b.content for b in listed.blocks)


def test_equal_rates_rank_representatives_by_settling_time():
    """roa_platform_line: every run converges at 0.1127 1/s; the best and worst are told apart by settling."""
    ds = synth({"init.l": ([-1.0, 0.5, 2.0], "list"), "init.theta_err": ([-1.0, 1.0], "list")})
    ds["outcome"][:] = 0
    ds["rate"][:] = 0.1127
    ds["settling_time"][..., 0] = np.array([[30.0, 20.0], [10.0, 25.0], [40.0, 35.0]])
    ds["settling_time"][..., 1] = 1.0
    picks = {p["name"]: p for p in M.representative_runs(ds)}
    assert picks["best"]["at"] == {"init.l": 0.5, "init.theta_err": -1.0} and "settled first" in picks["best"]["why"]
    assert picks["worst"]["at"] == {"init.l": 2.0, "init.theta_err": -1.0}
    assert R.inspect_command("D", {"init.l": -0.6000000000000001, "sample": 3}) == (
        "jaxmm inspect D --at init.l=-0.6 --at sample=3 --out OUT")  # fmt: skip


# --- the step the rollouts ran at ------------------------------------------------------------------------
def _step_paragraph(ds):
    rep = R.build(ds)
    texts = [b.content for b in rep.blocks if b.kind == "p" and str(b.content).startswith("Step:")]
    assert len(texts) == 1
    return texts[0], rep


def test_report_counts_reruns_and_the_unresolved_after_the_last_halving():
    ds = synth({"gains.K2": ([1.0, 10.0, 100.0, 1000.0], "log"), "gains.k3": ([0.5, 1.0], "lin")})
    ds.attrs.update(dt_requested="auto", dt_max=1e-3)
    ref = np.array([[0, 0], [0, 1], [1, 2], [3, 3]], np.int32)
    ds["dt_refinements"] = (("gains_K2", "gains_k3"), ref)
    ds["dt"] = (("gains_K2", "gains_k3"), 1e-3 / 2.0 ** (ref + np.array([[0], [0], [1], [2]])))
    outcome = np.zeros((4, 2), np.int32)
    outcome[3] = 5  # K2 = 1000: still numerically unresolved after 3 halvings
    outcome[0, 1] = 5  # ... and one that was never rerun (a fixed class: not counted as "after halving")
    ds["outcome"] = (("gains_K2", "gains_k3"), outcome)
    text, rep = _step_paragraph(ds)
    rerun = int((ref > 0).sum())  # 5, counted by hand: [0,1], [1,0], [1,1], [3,0], [3,1]
    assert f"{rerun} of 8 rollouts were rerun at smaller steps" in text
    assert "2 of those stayed numerically unresolved after the last halving (3 halvings at most)" in text
    assert "3 rollouts are numerically unresolved in all" in text
    table = next(b.content for b in rep.blocks if b.kind == "table" and b.content.header[0] == "RK4 step (s)")
    assert sum(int(r[1]) for r in table.rows) == 8 and sum(int(r[2]) for r in table.rows) == rerun


def test_report_says_a_fixed_step_and_what_it_left_unresolved():
    ds = synth({"gains.K2": ([1.0, 10.0, 100.0], "log")})
    ds.attrs.update(dt_requested=1e-3)
    ds["dt"] = (("gains_K2",), np.full(3, 1e-3))
    ds["outcome"] = (("gains_K2",), np.array([0, 0, 5], np.int32))
    text, _ = _step_paragraph(ds)
    assert text.startswith("Step: fixed, dt = 0.001 s") and "1 of 3 numerically unresolved" in text
    assert 'dt = "auto"' in text


def test_real_report_step_paragraph_agrees_with_the_store(real_report):
    from jaxmm.studies.sweep.store import open_results

    out, _ = real_report
    ds = open_results(out)
    assert ds.attrs["dt_requested"] == "auto"  # the default
    text, _ = _step_paragraph(ds)
    rerun = int((ds["dt_refinements"].values > 0).sum())
    assert f"{rerun} of 8 rollouts were rerun" in text
    md = (out / "report" / "report.md").read_text()
    assert text in md
