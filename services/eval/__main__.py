"""``python -m services.eval`` is ``lead eval``."""

from services.eval.main import main

raise SystemExit(main())
