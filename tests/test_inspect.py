"""From a map back to a rollout, and the store as plain xarray sees it: one tiny real sweep (nh,nh kinematic,
2 gains x 2 Monte-Carlo starts, 0.5 s), ``jaxmm inspect`` on it, ``jaxmm report``'s re-run rollouts; and the
trajectory figures' flag marks and torque scale on hand-made views."""

from __future__ import annotations

import json

import numpy as np
import pytest
import xarray as xr

from jaxmm import cli

SPEC = """description = "inspect test: 2 gains x 2 starts"
[sweep]
system = "nhnh"
mode = "kinematic"
t_final = 0.5
dt = 1e-2
chunk_size = 4
[[axis]]
key = "gains.k3"
log = [0.5, 2.0, 2]
[montecarlo]
samples = 2
seed = 3
[montecarlo.box]
"init.l" = [0.2, 0.6]
"""


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    from jaxmm.studies.sweep import parse_spec
    from jaxmm.studies.sweep.run import run_sweep

    out = tmp_path_factory.mktemp("inspect") / "sw"
    spec = parse_spec(SPEC, "inspect_test.toml")
    run_sweep(spec, out, progress=False)
    return out, spec


# --- the store's conventions ----------------------------------------------------------------------------
def test_dimensions_select_by_keyword_and_keep_the_key(sweep):
    from jaxmm.studies.sweep.store import open_results

    out, spec = sweep
    ds = open_results(out)
    assert ds["outcome"].dims == ("gains_k3", "sample")
    assert ds["gains_k3"].attrs["key"] == "gains.k3" and ds["init_l"].attrs["key"] == "init.l"
    np.testing.assert_array_equal(ds["init_l"].values, spec.samples()["init.l"])
    one = ds.sel(gains_k3=2.0, sample=1)  # keyword selection, no dict needed
    assert one["final_error"].dims == ("subsystem",)
    for name in [*ds.data_vars, *ds.coords]:  # every variable and coordinate explains itself
        assert ds[name].attrs.get("units") and ds[name].attrs.get("long_name"), name
    assert ds["init_l"].attrs["units"] == "m" and ds["rate"].attrs["units"] == "1/s"
    o = ds["outcome"].attrs
    assert o["flag_values"] == list(range(6)) and o["flag_meanings"].split()[0] == "converged"


def test_plain_open_zarr_explains_itself_and_reshapes(sweep):
    from jaxmm.studies.sweep.store import open_results

    out, _ = sweep
    flat = xr.open_zarr(out / "results.zarr", consolidated=False).load()
    assert "set_index(run=['gains_k3', 'sample'])" in flat.attrs["comment"] and flat.attrs["title"]
    assert json.loads(flat.attrs["dims"]) == ["gains_k3", "sample"]
    assert json.loads(flat.attrs["subsystem_labels"]) == ["platform", "arm"]
    assert flat["gains_k3"].attrs["key"] == "gains.k3" and flat["gains_k3"].dims == ("run",)
    shaped = flat.set_index(run=["gains_k3", "sample"]).unstack("run")  # what the comment says to do
    ds = open_results(out)
    np.testing.assert_array_equal(shaped["outcome"].transpose("gains_k3", "sample").values, ds["outcome"].values)
    np.testing.assert_array_equal(
        shaped["final_error"].transpose("gains_k3", "sample", "subsystem").values, ds["final_error"].values
    )
    np.testing.assert_array_equal(shaped["init_l"].isel(gains_k3=0).values, ds["init_l"].values)


# --- jaxmm inspect ----------------------------------------------------------------------------------------
def test_inspect_re_runs_the_nearest_rollout(sweep, tmp_path, capsys):
    from jaxmm.studies.sweep.store import open_results

    out, spec = sweep
    o = tmp_path / "one"
    assert cli.main(["inspect", str(out), "--at", "gains.k3=1.7", "--at", "sample=1", "--out", str(o), "-q"]) == 0
    printed = capsys.readouterr().out
    assert "gains.k3 = 2, the grid value nearest to 1.7" in printed and "agrees with" in printed
    rec = json.loads((o / "run.json").read_text())
    assert rec["at"] == {"gains.k3": 2.0, "sample": 1} and rec["run_index"] == 3 and rec["agrees_with_sweep"]
    # the rollout's start is the sweep's run 3 (an independent rebuild through the spec)
    x0 = np.asarray(spec.batch([3])["x0"][0])
    traj = np.load(o / "trajectory.npz")
    np.testing.assert_allclose(traj["state"][0, :7], x0[:7], rtol=0, atol=1e-15)
    ds = open_results(out)
    np.testing.assert_allclose(rec["summary"]["final_error"]["platform"],
                               float(ds["final_error"].sel(gains_k3=2.0, sample=1, subsystem="platform")),
                               rtol=1e-9)  # fmt: skip
    assert rec["gains"]["k3"] == 2.0
    names = set(rec["files"]["figures"])
    assert "errors.png" in names and "torques.png" not in names  # kinematic mode: no all-zero torque figure
    assert all((o / n).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for n in names)
    # by the Dataset's names, and by a sampled key's value: the nearest sample
    o2 = tmp_path / "two"
    l0 = float(spec.samples()["init.l"][0])
    assert cli.main(["inspect", str(out), "--at", "gains_k3=0.5", "--at", f"init_l={l0 + 1e-3}", "--out", str(o2),
                     "-q"]) == 0  # fmt: skip
    assert json.loads((o2 / "run.json").read_text())["at"] == {"gains.k3": 0.5, "sample": 0}


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--at", "gains.k3=2"], ["--at sample=I is needed"]),
        (["--at", "sample=0"], ["--at gains.k3=VALUE is needed", "0.5, 2"]),
        (["--at", "gains.K2=1", "--at", "sample=0"], ["gains.K2", "not a dimension"]),
        (["--at", "gains.k3=1", "--at", "sample=0", "--exact"], ["not a grid value", "--exact"]),
        (["--at", "gains.k3=2", "--at", "sample=5"], ["sample=5", "0 .. 1"]),
        (["--at", "gains.k3"], ["KEY=VALUE"]),
    ],
)
def test_inspect_bad_input_exits_2_and_writes_nothing(sweep, tmp_path, capsys, argv, words):
    out, _ = sweep
    o = tmp_path / "never"
    assert cli.main(["inspect", str(out), *argv, "--out", str(o), "-q"]) == 2
    err = capsys.readouterr().err
    assert all(w in err for w in words), err
    assert not o.exists()


def test_report_re_runs_representative_rollouts(sweep, capsys):
    out, _ = sweep
    assert cli.main(["report", str(out), "-q"]) == 0
    md = (out / "report" / "report.md").read_text()
    assert "## Representative rollouts" in md and "jaxmm inspect" in md
    figs = [line for line in md.splitlines() if line.startswith("![") and "rollouts/" in line]
    assert figs, md
    for line in figs:
        path = out / "report" / line.split("](")[1].rstrip(")")
        assert path.is_file() and (path.parent / "run.json").is_file()
        assert json.loads((path.parent / "run.json").read_text())["agrees_with_sweep"]
    page = (out / "report" / "report.html").read_text()
    assert page.count("data:image/png;base64,") == md.count("![")


def test_sweep_compiles_the_report_re_runs_while_computing(tmp_path, monkeypatch):
    """``jaxmm sweep`` builds the report's re-run Simulator while its chunks compute (cli.sweep.warm_reruns, two
    chunks: one per device thread where there are two): the re-runs then use it, traced once, and write the same
    trajectories, bit for bit, as a later ``jaxmm report`` that builds its own."""
    from jaxmm.cli import sweep as cli_sweep

    path = tmp_path / "s.toml"
    path.write_text(SPEC.replace("chunk_size = 4", "chunk_size = 2"))
    out, seen = tmp_path / "sw", []
    real = cli_sweep.warm_reruns

    def warm(spec, ctx, sims):
        real(spec, ctx, sims)
        seen.append(sims)

    monkeypatch.setattr(cli_sweep, "warm_reruns", warm)
    assert cli.main(["sweep", str(path), "--out", str(out), "-q"]) == 0
    [sims] = seen
    [(key, sim)] = sims.items()  # the re-runs found the warmed one under their own key: no other was built
    assert sim.n_traces == 1 and key[1] == cli.inspect.SAVE_DT
    base = out / "report" / "rollouts"
    first = {p.parent.name: p.read_bytes() for p in base.glob("*/trajectory.npz")}
    assert first  # (this sweep has one pick: its worst)
    assert cli.main(["report", str(out), "-q"]) == 0
    assert {p.parent.name: p.read_bytes() for p in base.glob("*/trajectory.npz")} == first


def test_no_warm_up_for_a_step_chosen_per_rollout_or_a_long_rollout(monkeypatch):
    """warm_reruns builds nothing where the re-runs' step is each pick's own (dt = "auto") or where one rollout
    has more than WARM_MAX_STEPS steps (the extra rollout would cost more than the compile it saves)."""
    from jaxmm.cli import sweep as cli_sweep
    from jaxmm.cli._common import Context
    from jaxmm.runtime import Settings
    from jaxmm.studies.sweep import parse_spec

    ctx = Context(argv=[], settings=Settings(), quiet=True)
    auto, sims = parse_spec(SPEC.replace("dt = 1e-2", 'dt = "auto"'), "a.toml"), {}
    cli_sweep.warm_reruns(auto, ctx, sims)
    assert sims == {}
    monkeypatch.setattr(cli_sweep, "WARM_MAX_STEPS", 49)  # SPEC: 0.5 s at dt 1e-2, 50 steps
    cli_sweep.warm_reruns(parse_spec(SPEC, "s.toml"), ctx, sims)
    assert sims == {}


# --- trajectory figures ------------------------------------------------------------------------------------
def _view(mode="dynamic", flags=None, spike=True):
    from jaxmm.report.figures import TrajectoryView

    t = np.linspace(0.0, 20.0, 2001)
    tau = np.stack([np.sin(t), np.cos(t), 10 + 0 * t, 0.2 + 0 * t], axis=1)
    if spike:
        tau[:3] = [[-42.9, 52.9, 20.0, 47.1]] * 3  # the t = 0 spike of the paper run
    names = ("x", "y", "theta", "th1", "th2", "th3", "psi", "v", "omega", "u1", "u2")
    state = np.zeros((t.size, len(names)))
    state[:, 0] = t
    decay = np.exp(-0.1 * t)
    sig = dict(l=decay, theta_err=0.5 * decay, l_m=0.1 * np.exp(-2 * t), theta_m_err=0.05 * np.exp(-2 * t),
               e_x=0.01 * decay, e_z=0.02 * decay)  # fmt: skip
    return TrajectoryView(system="nhnh", mode=mode, t=t, state=state, state_names=names, tau=tau,
                          tau_names=("tau_R", "tau_L", "tau_1", "tau_w"), signals=sig,
                          desired_xy=np.stack([t, 0 * t], 1), flags=flags or {})  # fmt: skip


def test_every_time_panel_marks_the_first_flag():
    from jaxmm.report import figures as F

    figs = F.simulate_figures(_view(flags={"K_l or J near-singular": 7.1}))
    assert list(figs) == list(F.figure_names("nhnh"))
    for name, fig in figs.items():
        for ax in fig.axes:
            vertical = [ln for ln in ax.get_lines() if list(ln.get_xdata()) == [7.1, 7.1]]
            texts = [t.get_text() for t in ax.texts]
            if name == "platform_xy.png":
                assert not vertical  # not a time axis
                continue
            assert vertical and any("first flag: K_l or J near-singular, t = 7.1 s" in t for t in texts), name
        assert "dynamic mode" in fig.get_suptitle()  # system and mode in every title


def test_torques_are_scaled_to_the_bulk_not_the_spike():
    from jaxmm.report import figures as F

    fig = F.torques(_view())
    wheels = fig.axes[0]
    lo, hi = wheels.get_ylim()
    assert hi < 5 and lo > -5  # the sin / cos are readable: the +-50 N m spike is off scale ...
    assert any("off scale" in t.get_text() and "-42.9 N m at t = 0 s" in t.get_text() for t in wheels.texts)
    calm = F.torques(_view(spike=False)).axes[0].get_ylim()  # ... and without a spike nothing is clipped
    assert calm[0] <= -1 and calm[1] >= 1
    assert F.robust_limits(np.sin(np.linspace(0, 10, 500))) is None
    assert "torques.png" not in F.figure_names("nhnh", "kinematic")


def test_summary_line_in_kinematic_mode_has_no_peak_input():
    diag = {"flags": [], "first_flag_time": None, "peak_tau": {"tau_R": 0.0}, "min_margin_platform": 1.0,
            "min_margin_arm": None, "min_rcond": 0.1, "max_kl_norm": 2.0, "matrix": "K_l"}  # fmt: skip
    assert "peak |tau|: n/a (kinematic mode" in cli.simulate.summary_line(diag, None, "kinematic")
    assert "peak |tau|: tau_R 0" in cli.simulate.summary_line(diag, None, "dynamic")
