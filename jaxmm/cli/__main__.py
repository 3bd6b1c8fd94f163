"""``python -m jaxmm.cli ...``: the same command line as the ``jaxmm`` script."""

from . import main

raise SystemExit(main())
