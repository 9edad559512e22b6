"""``python -m pdcouple``: see :mod:`pdcouple.cli`."""

from .cli import main

raise SystemExit(main())
