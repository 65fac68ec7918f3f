"""``lead``: the one command of the stack.

Each subcommand is a service or tool; ``python -m services.<name>`` runs
the same code. Only working subcommands are registered here.
"""

from __future__ import annotations

import argparse
import sys

from services.common import router

__all__ = ["main"]

_SUBCOMMANDS = (router,)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lead",
        description="LeAD on Zenoh: an end-to-end planner and an LLM driving together.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in _SUBCOMMANDS:
        module.add_parser(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    handler = getattr(args, "handler", None)
    if handler is None:
        parser.print_help(sys.stderr)
        return 2
    return int(handler(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
