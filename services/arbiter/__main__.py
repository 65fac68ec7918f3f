"""``python -m services.arbiter`` is ``lead arbiter``."""

from services.arbiter.main import main

raise SystemExit(main())
