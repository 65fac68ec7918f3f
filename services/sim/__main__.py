"""``python -m services.sim`` is ``lead sim``."""

from services.sim.main import main

raise SystemExit(main())
