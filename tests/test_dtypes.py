"""float32 is an option whose accuracy is measured, not assumed: the same rollouts in each dtype against float64.

Each case runs the default (generated) right-hand side in the dtype under test and the float64 run of the same
configuration; end states, torques and the summaries' error norms must agree to the dtype's tolerance (measured
below, with margin), outcome codes exactly.
"""

import numpy as np
import pytest
from helpers import DTYPE_TOL, rel

import jaxmm

# float32 compiles the generated XLA form (the C kernels are float64; the (nh,nh) dynamic form takes ~50 s on 2
# cores): (nh,h) kinematic by default, the rest with -m slow
CASES = [("nhh", "kinematic"), *(pytest.param(*c, marks=pytest.mark.slow) for c in
                                 (("nhnh", "dynamic"), ("nhh", "dynamic"), ("nhnh", "kinematic")))]  # fmt: skip


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("name,mode", CASES)
def test_dtype_against_float64(name, mode, dtype):
    S = jaxmm.get_system(name)
    x0 = np.asarray(S.paper_state()) + np.random.default_rng(5).normal(0.0, 0.05, (4, S.n_x))
    kw = dict(t_final=0.2, dt=1e-3, mode=mode, save_dt=0.05)
    ref = jaxmm.Simulator(name, **kw).run(x0=x0)
    sim = jaxmm.Simulator(name, dtype=dtype, **kw)
    res = sim.run(x0=x0)
    assert res.state.dtype == np.dtype(dtype) and sim.rhs_kind == ("generated (c)" if dtype == "float64" else
                                                                      "generated (xla)")  # fmt: skip
    tol = DTYPE_TOL[dtype]
    print(f"{name} {mode} {dtype}: state {rel(ref.state, res.state):.1e}")  # measured: float32 8e-7 to 1.4e-5
    assert rel(ref.state, res.state) < tol, rel(ref.state, res.state)
    # torques are large numbers (tens of N m): relative to their own scale
    scale = 1.0 + np.max(np.abs(ref.tau))
    assert np.max(np.abs(ref.tau - res.tau)) / scale < tol
    assert rel(ref.summary["final_error"], res.summary["final_error"]) < tol
    np.testing.assert_array_equal(ref.summary["outcome"], res.summary["outcome"])
