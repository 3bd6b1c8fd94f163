"""One source for each fact: the tables the edges read agree with the code that produces the values."""

import jax
import jax.numpy as jnp
import numpy as np

import jaxmm
from jaxmm import choices, fields, outcomes, summaries
from jaxmm.cli import tune as cli_tune
from jaxmm.models.lagrange import CORIOLIS_FACTORIZATIONS
from jaxmm.studies import tune
from jaxmm.studies.sweep.store import VARIABLES
from jaxmm.systems import MODES, SYSTEMS
from jaxmm.systems.theory import CONDITIONS, bit_texts, conditions


def test_metrics_table_is_what_finalize_returns():
    """summaries.METRICS names every metric of finalize, with its trailing dimensions and kind."""
    for system in SYSTEMS.values():
        n_tau = system.mechanism.n_tau
        acc = summaries.init(n_tau, jnp.float64)
        out = jax.eval_shape(lambda a: summaries.finalize(a, dt=1e-3, n_steps=10, cfg=summaries.SummaryConfig()), acc)
        assert set(out) == set(summaries.METRICS)
        sizes = {"subsystem": len(summaries.SUBSYSTEMS), "tau": n_tau}
        for name, m in summaries.METRICS.items():
            assert out[name].shape == tuple(sizes[d] for d in m.dims), name
            assert jnp.issubdtype(out[name].dtype, jnp.integer) == m.integer, name
    # the store holds exactly the metrics plus its own per-run variables (step, refinements, conditions, start margin)
    assert set(VARIABLES) == set(summaries.METRICS) | {"dt", "dt_refinements", "conditions_violated", "start_margin"}


def test_outcome_and_flag_tables():
    assert len(outcomes.OUTCOMES) == len(outcomes.OUTCOME_COLORS) == outcomes.UNRESOLVED + 1
    assert [outcomes.outcome_name(c) for c in range(6)] == list(outcomes.OUTCOMES)
    assert outcomes.outcome_name(17) == "code 17" and outcomes.outcome_color(-1) == outcomes.UNKNOWN_COLOR
    bits = outcomes.FLAG_BITS
    assert bits == tuple(1 << i for i in range(len(bits)))  # one bit each, in the order of first_step
    assert outcomes.describe_flags(outcomes.FLAG_SINGULAR | outcomes.FLAG_NONFINITE) == [
        outcomes.FLAG_NAMES[outcomes.FLAG_NONFINITE],
        outcomes.FLAG_NAMES[outcomes.FLAG_SINGULAR],
    ]
    a = outcomes.outcome_attrs()
    assert a["flag_values"] == list(range(6)) and len(a["flag_meanings"].split()) == 6
    assert outcomes.flag_attrs()["flag_masks"] == list(bits)


def test_choice_names_agree_with_their_implementations():
    assert set(choices.SYSTEM_NAMES) == set(SYSTEMS)
    assert {k: v.description for k, v in SYSTEMS.items()} == choices.SYSTEM_DESCRIPTIONS
    assert choices.MODES == MODES and choices.CORIOLIS_FACTORIZATIONS == CORIOLIS_FACTORIZATIONS
    assert fields.RHS_CHOICES == choices.RHS
    assert cli_tune.OBJECTIVES == tune.OBJECTIVES


def test_condition_table_covers_the_theorems():
    assert list(CONDITIONS["nhh"]) == ["k3", "K1"] and list(CONDITIONS["nhnh"]) == ["k3", "K1", "Lambda", "K2"]
    assert list(conditions("nhnh", "kinematic")) == ["k3", "Lambda"]  # K1, K2 act on the velocity loop only
    assert bit_texts("nhnh") == ["k3 > 1/2", "K1 > 1/2", "Lambda > I/2", "K2 > Kmax^2/2"]
    g = jaxmm.NHNH.paper_gains()
    assert CONDITIONS["nhnh"]["Lambda"].scalar(g) == 2.0
    k2 = CONDITIONS["nhnh"]["K2"]
    assert k2.holds(g, 3.2649191) and not k2.holds(jaxmm.NHNH.Gains(K2=5.0), 3.2649191)
    assert k2.holds(g, None) is None and np.isnan(k2.bound(np.nan))
