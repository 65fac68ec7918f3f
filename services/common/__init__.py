"""Plumbing shared by every service: the bus, config, logging, CLI flags."""
