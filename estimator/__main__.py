"""``python -m estimator``: the companion (``hullwatch-companion``)."""

import sys

from estimator.cli import main

sys.exit(main())
