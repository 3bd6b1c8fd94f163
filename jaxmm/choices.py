"""The names of jaxmm's static choices, defined here once (no JAX imported, so the CLI can list them fast).

The modules that implement each choice import its names from here; tests check the two agree.
"""

SYSTEM_NAMES = ("nhh", "nhnh")  # jaxmm.systems.SYSTEMS
SYSTEM_KINDS = {"nhh": "(nh,h)", "nhnh": "(nh,nh)"}
SYSTEM_DESCRIPTIONS = {
    "nhh": "unicycle + holonomic RTR arm, type (nh,h)",
    "nhnh": "unicycle + nonholonomic 3-pendulum, type (nh,nh)",
}
MODES = ("dynamic", "kinematic")  # jaxmm.systems.base.System.rhs
CORIOLIS_FACTORIZATIONS = ("christoffel", "alternative")  # jaxmm.models.lagrange
SCENARIOS = ("paper",)  # jaxmm.scenarios.scenario
RHS = ("generated", "reference")  # jaxmm.fields.build_field
CONDITION_CRITERIA = ("decay", "strict")  # jaxmm.studies.conditions.CRITERIA
