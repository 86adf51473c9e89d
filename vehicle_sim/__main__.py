"""``python -m vehicle_sim``: the ``hullwatch-sim`` command."""

from vehicle_sim.cli import main

raise SystemExit(main())
