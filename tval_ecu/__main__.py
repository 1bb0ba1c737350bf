"""``python -m tval_ecu``: the same as ``tval-ecu``."""

from tval_ecu.cli import main

raise SystemExit(main())
