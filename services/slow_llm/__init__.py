"""The slow system: scene encoding, prompts, LLM backends and the worker
service that answers `lead/v1/llm/worker/<id>` (DESIGN §7)."""
