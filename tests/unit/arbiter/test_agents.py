"""What ``lead eval --agent {expert,ad,lead}`` starts for one stack."""

from __future__ import annotations

import pytest

from services.eval.main import AGENTS, _start_stack, build_parser


class Recorder:
    """Stands in for a ProcessGroup: records what would be started."""

    def __init__(self) -> None:
        self.started: list[tuple[str, tuple[str, ...]]] = []
        self.waited: list[tuple[str, str]] = []

    def start_lead(self, name: str, *args: str) -> str:
        self.started.append((name, args))
        return name

    def wait_ready(self, child: str, marker: str, timeout_s: float = 60.0) -> None:
        self.waited.append((child, marker))


def commands(agent: str, workers: int = 2) -> list[tuple[str, ...]]:
    group = Recorder()
    _start_stack(group, "tcp/127.0.0.1:7000", "r1", agent, workers)  # type: ignore[arg-type]
    assert len(group.waited) == len(group.started)  # every process is awaited
    return [args for _, args in group.started]


SESSION = ("--connect", "tcp/127.0.0.1:7000", "--run", "r1", "--log-json")


def test_the_agents_on_the_command_line() -> None:
    assert set(AGENTS) == {"expert", "ad", "lead"}
    args = build_parser().parse_args(["--routes", "x.yaml", "--agent", "lead"])
    assert args.workers == 2


def test_expert_is_the_sim_and_the_expert() -> None:
    assert commands("expert") == [("sim", *SESSION), ("expert", *SESSION)]


def test_ad_is_sim_planner_and_the_fast_arbiter_as_processes() -> None:
    assert commands("ad") == [
        ("sim", *SESSION),
        ("planner", *SESSION),
        ("arbiter", "--no-llm", *SESSION),
    ]


@pytest.mark.parametrize("workers", [1, 3])
def test_lead_adds_the_llm_workers(workers: int) -> None:
    got = commands("lead", workers)
    assert got[:3] == [("sim", *SESSION), ("planner", *SESSION), ("arbiter", *SESSION)]
    assert got[3:] == [
        ("worker", "--id", f"r1-w{k}", "--backend", "rule", *SESSION)
        for k in range(workers)
    ]
