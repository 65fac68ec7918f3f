"""Reading a model's answer and checking it against the offered decisions.

A model is asked for one JSON object (``research/llm_driving.md`` §5.2):
``perception`` (phase 1), ``feasibility`` (phase 2, one entry per offered
option), ``decision`` (phase 3) and ``rationale``. Servers and models
deliver it in many shapes: clean JSON, JSON inside prose or a code fence,
JSON after a ``<think>`` block, truncated JSON, or only a final line such
as ``FINAL: HOLD``. :func:`parse_answer` reads what it can;
:func:`validate` turns it into a decision, and anything that does not name
exactly one of the offered ids becomes HOLD with the reason recorded.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from typing import Any

from schemas.llm import Decision, ReasoningTrace

__all__ = [
    "ParsedAnswer",
    "Verdict",
    "answer_from_json",
    "find_json_object",
    "parse_answer",
    "strip_thinking",
    "validate",
]

MAX_FIELD_CHARS = 2000
"""Reasoning text kept per field (a runaway model must not bloat records)."""

_THINK = re.compile(r"<think>.*?</think>", re.DOTALL | re.IGNORECASE)
_FINAL_PATTERNS = (
    re.compile(r'"decision"\s*:\s*"([A-Za-z_]+)"'),
    re.compile(r"\bFINAL(?:\s+DECISION)?\s*[:=]\s*\**\s*([A-Za-z_]+)", re.IGNORECASE),
    re.compile(r"####\s*([A-Za-z_]+)"),
    re.compile(r"\bDECISION\s*[:=]\s*\**\s*([A-Za-z_]+)", re.IGNORECASE),
)


@dataclass(frozen=True)
class ParsedAnswer:
    """What could be read from a model's text."""

    decision: str | None
    """The decision id as written (not yet checked), or None."""
    path: str
    """How it was read: ``json``, ``text`` or ``none``."""
    perception: str = ""
    feasibility: list[dict[str, Any]] = field(default_factory=list)
    rationale: str = ""
    problem: str = ""
    """Why nothing usable was found (for ``path == "none"``)."""


@dataclass(frozen=True)
class Verdict:
    """The checked outcome: the decision to execute and why."""

    decision: Decision
    valid: bool
    fallback_reason: str | None
    reasoning: ReasoningTrace


def strip_thinking(text: str) -> str:
    """Drop ``<think>…</think>`` blocks; an unclosed one swallows the rest."""
    text = _THINK.sub("", text)
    lower = text.lower()
    if "<think>" in lower:
        text = text[: lower.index("<think>")]
    elif "</think>" in lower:  # the opening tag was in the prompt template
        text = text[lower.rindex("</think>") + len("</think>") :]
    return text.strip()


def find_json_object(text: str) -> dict[str, Any] | None:
    """The first JSON object in ``text`` that has a ``decision`` key."""
    stripped = text.strip()
    try:
        value = json.loads(stripped)
    except ValueError:
        value = None
    if isinstance(value, dict):
        return value if "decision" in value else None
    decoder = json.JSONDecoder()
    for match in re.finditer(r"\{", text):
        try:
            value, _ = decoder.raw_decode(text, match.start())
        except ValueError:
            continue
        if isinstance(value, dict) and "decision" in value:
            return value
    return None


def _text(value: Any) -> str:
    if value is None:
        return ""
    text = value if isinstance(value, str) else json.dumps(value, ensure_ascii=False)
    return text[:MAX_FIELD_CHARS]


def answer_from_json(obj: dict[str, Any]) -> ParsedAnswer:
    """A parsed answer from a decoded JSON object (any field may be odd)."""
    decision = obj.get("decision")
    feasibility = obj.get("feasibility")
    entries = (
        [e for e in feasibility if isinstance(e, dict)]
        if isinstance(feasibility, list)
        else []
    )
    return ParsedAnswer(
        decision=decision if isinstance(decision, str) else None,
        path="json",
        perception=_text(obj.get("perception")),
        feasibility=entries[:32],
        rationale=_text(obj.get("rationale")),
        problem="" if isinstance(decision, str) else "the decision is not a string",
    )


def parse_answer(text: str) -> ParsedAnswer:
    """Read an answer from a model's text: JSON first, then a final line."""
    body = strip_thinking(text)
    if not body:
        return ParsedAnswer(None, "none", problem="the answer is empty")
    obj = find_json_object(body)
    if obj is not None:
        return answer_from_json(obj)
    for pattern in _FINAL_PATTERNS:
        found = pattern.findall(body)
        if found:
            return ParsedAnswer(
                found[-1], "text", rationale=body[-MAX_FIELD_CHARS:].strip()
            )
    return ParsedAnswer(
        None, "none", problem="no JSON answer and no final decision line in the answer"
    )


def _feasibility_text(entries: list[dict[str, Any]]) -> str:
    lines = []
    for entry in entries:
        option = _text(entry.get("option")) or "?"
        feasible = entry.get("feasible")
        verdict = (
            "feasible"
            if feasible is True
            else "not feasible"
            if feasible is False
            else "?"
        )
        lines.append(f"{option}: {verdict} — {_text(entry.get('reason'))}")
    return "\n".join(lines)[:MAX_FIELD_CHARS]


def validate(
    parsed: ParsedAnswer, offered: list[Decision] | tuple[Decision, ...]
) -> Verdict:
    """The decision to execute: the named one if offered, else HOLD."""
    trace = ReasoningTrace(
        perception=parsed.perception,
        feasibility=_feasibility_text(parsed.feasibility),
        decision=(
            f"{parsed.decision}: {parsed.rationale}"
            if parsed.decision
            else parsed.rationale
        )[:MAX_FIELD_CHARS],
    )
    if parsed.decision is None:
        return Verdict(Decision.HOLD, False, parsed.problem or "no decision", trace)
    name = parsed.decision.strip().upper()
    try:
        decision = Decision(name)
    except ValueError:
        return Verdict(
            Decision.HOLD,
            False,
            f"the answer names {parsed.decision[:60]!r}, which is no decision id",
            trace,
        )
    if decision not in offered:
        return Verdict(
            Decision.HOLD,
            False,
            f"the answer names {decision.value}, which was not offered",
            trace,
        )
    return Verdict(decision, True, None, trace)
