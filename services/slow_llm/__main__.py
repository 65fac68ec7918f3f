"""``python -m services.slow_llm`` = ``lead worker``."""

from services.slow_llm.main import main

raise SystemExit(main())
