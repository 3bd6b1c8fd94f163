"""dt = "auto": stiffness-aware step classes, and unresolved (too stiff) steps never reported as divergence."""

import numpy as np
import pytest

import jaxmm
from jaxmm.outcomes import OUTCOMES, UNRESOLVED
from jaxmm.simulate import dt_classes
from jaxmm.studies.sweep import parse_spec
from jaxmm.studies.sweep.run import run_sweep
from jaxmm.studies.sweep.store import open_results
from jaxmm.summaries import RK4_STABILITY_BOUND

SPEC = """
description = "closed-loop stable but stiff gains"
[sweep]
system = "nhnh"
t_final = 0.3
dt = {dt}
dt_max = 1e-3
chunk_size = 2
[[axis]]
key = "gains.K2"
values = [100.0, 2000.0]
"""


def test_dt_classes_halve_until_resolved():
    lam = np.array([1.0, 1000.0, 1975.0, 2.0e4, np.inf, np.nan])
    k = dt_classes(lam, dt_max=1e-3, safety=0.7, k_max=12)
    dt = 1e-3 / 2.0**k
    bound = 0.7 * RK4_STABILITY_BOUND
    finite = np.isfinite(lam)
    assert np.all(lam[finite] * dt[finite] <= bound)  # resolved at the chosen step ...
    # ... and the step is the largest halving of dt_max that is (one more doubling is not, unless k = 0)
    assert np.all((k[finite] == 0) | (lam[finite] * 2 * dt[finite] > bound))
    assert list(k[~finite]) == [12, 12]


@pytest.fixture(scope="module")
def fixed_and_auto(tmp_path_factory):
    out = {}
    for name, dt in (("fixed", "1e-3"), ("auto", '"auto"')):
        d = tmp_path_factory.mktemp(name)
        run_sweep(parse_spec(SPEC.format(dt=dt), f"{name}.toml"), d, progress=False)
        out[name] = open_results(d)
    return out


def test_stiff_gain_is_unresolved_at_fixed_dt_and_resolved_with_auto(fixed_and_auto):
    fixed, auto = fixed_and_auto["fixed"], fixed_and_auto["auto"]
    # K2 = 2000 needs |lambda| ~ 2000/100 * 1975 ~ 4e4 1/s: dt = 1e-3 gives |lambda dt| ~ 40 >> 2.78.
    o_fixed = fixed.outcome.sel(gains_K2=2000.0).item()
    assert OUTCOMES[o_fixed] == "numerically unresolved", OUTCOMES[o_fixed]
    assert fixed.max_lam_dt.sel(gains_K2=2000.0).item() > RK4_STABILITY_BOUND
    # With auto the same closed loop is resolved and the arm error decays (it is closed-loop stable).
    stiff = auto.sel(gains_K2=2000.0)
    assert stiff.outcome.item() != UNRESOLVED
    assert stiff.max_lam_dt.item() <= RK4_STABILITY_BOUND
    assert stiff.dt.item() < 1e-4
    arm0, arm1 = stiff.initial_error.sel(subsystem="arm").item(), stiff.final_error.sel(subsystem="arm").item()
    # Large K2 makes the velocity loop fast, so the arm follows the ideal xi_m(t) = exp(-Lambda t) xi_m(0):
    # Lambda = 2 I over 0.3 s gives exp(-0.6) = 0.549 (measured 0.544; the platform coupling explains the rest).
    assert np.isfinite(arm1)
    assert arm1 / arm0 == pytest.approx(np.exp(-0.6), abs=0.05)
    # The mild gain keeps a large step (grouping: not everything at the smallest dt).
    assert auto.dt.sel(gains_K2=100.0).item() >= 4 * stiff.dt.item()


def test_auto_agrees_with_a_fixed_small_step(fixed_and_auto):
    """The auto run of K2 = 100 (dt = 5e-4) matches a direct rollout at that step."""
    auto = fixed_and_auto["auto"].sel(gains_K2=100.0)
    sc = jaxmm.apply_overrides(jaxmm.scenario("nhnh"), "nhnh", {"gains.K2": 100.0})
    res = jaxmm.Simulator("nhnh", t_final=0.3, dt=auto.dt.item()).run(x0=sc.x0, gains=sc.gains)
    np.testing.assert_allclose(auto.final_error.values, res.summary["final_error"], rtol=1e-12, atol=1e-15)
