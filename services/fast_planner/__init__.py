"""The fast system: the end-to-end network, dataset collection, training
and the planner service (DESIGN §6)."""
