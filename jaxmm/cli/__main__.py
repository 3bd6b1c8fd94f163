"""``python -m jaxmm.cli ...``: the same as the ``jaxmm`` console script."""

from . import run

run()
