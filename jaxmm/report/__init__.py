"""Output edge: figures, maps, tables and documents drawn from results (never imported by the numerical core).

- :mod:`~jaxmm.report.figures`: the trajectory figures of ``jaxmm simulate``;
- :mod:`~jaxmm.report.maps`, :mod:`~jaxmm.report.render`: the sweep report, from a results Dataset alone;
- :mod:`~jaxmm.report.studies`: the figures and tables of condition studies;
- :mod:`~jaxmm.report.tuning`: the tuning report of ``jaxmm tune`` (figures, report.md, report.html).

Importing this package imports nothing heavy; its modules import matplotlib.
"""
