"""The arbiter: fast safety controller, handoff state machine, slow safety
controller and the LLM worker client (DESIGN §6, §7)."""
