"""``python -m safe_cce.sweep``: see :mod:`safe_cce.sweep.cli`."""
from safe_cce.sweep.cli import main

raise SystemExit(main())
