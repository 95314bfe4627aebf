"""``python -m wing_inspection.cli``."""

from wing_inspection.cli import main

raise SystemExit(main())
