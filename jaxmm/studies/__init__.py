"""Studies built on the simulator: declarative sweeps (:mod:`~jaxmm.studies.sweep`), condition studies
(:mod:`~jaxmm.studies.conditions`) and gain tuning (:mod:`~jaxmm.studies.tune`).

They compute and store; they parse no arguments and draw nothing (the CLI and :mod:`jaxmm.report` do).
"""
