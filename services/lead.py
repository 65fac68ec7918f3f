"""``lead``: the one command of the stack.

``lead <command> [args]`` runs that command's own ``main`` with the rest
of the arguments; ``python -m services.<name>`` runs the same code. Only
working commands are registered here.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable

__all__ = ["COMMANDS", "main"]

COMMANDS: dict[str, tuple[str, str]] = {
    "router": ("services.common.router", "run a Zenoh router (one per host)"),
    "sim": (
        "services.sim.main",
        "run the world service; `lead sim render` draws a town",
    ),
    "expert": ("services.sim.expert_main", "drive routes with the privileged expert"),
    "planner": (
        "services.fast_planner.main",
        "run the end-to-end planner: sensor frames in, plans out",
    ),
    "collect": (
        "services.fast_planner.collect",
        "drive the expert over random routes and save planner training data",
    ),
    "train": (
        "services.fast_planner.train",
        "train the planner network on collected data (CPU)",
    ),
    "arbiter": (
        "services.arbiter.main",
        "turn plans into controls; hand over to the LLM workers when stuck",
    ),
    "worker": (
        "services.slow_llm.main",
        "run an LLM worker of the slow system (rule-based or OpenAI-compatible)",
    ),
    "eval": (
        "services.eval.main",
        "drive every route of a file and score it like Leaderboard 1.0",
    ),
    "ablation": (
        "services.eval.ablation",
        "the paper's ablation: AD and LeAD on the same routes and seeds",
    ),
    "record": (
        "services.viz.record_main",
        "write a running stack's run to an MCAP file",
    ),
    "view": ("services.viz.view_main", "serve a running stack live to Foxglove"),
    "bench": (
        "services.eval.bench",
        "print this machine's performance figures as JSON",
    ),
}
"""Command -> (module with ``main(argv)``, one-line help)."""


def _usage() -> str:
    lines = [
        "usage: lead COMMAND [ARGS...]",
        "",
        "LeAD on Zenoh: an end-to-end planner and an LLM driving together.",
        "",
        "commands:",
    ]
    width = max(len(name) for name in COMMANDS)
    lines += [f"  {name:<{width}}  {text}" for name, (_, text) in COMMANDS.items()]
    lines += ["", "`lead COMMAND --help` describes each command."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage(), file=sys.stdout if argv else sys.stderr)
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"lead: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    entry: Callable[[list[str]], int] = module.main
    return int(entry(rest) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
