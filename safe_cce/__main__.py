"""``python -m safe_cce``: the ``safe-cce`` command line (see :mod:`safe_cce.cli`)."""
from safe_cce.cli import main

raise SystemExit(main())
