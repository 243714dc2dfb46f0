"""``python -m CatheterRLPlannerLib.cli``."""

import sys

from . import main

sys.exit(main())
