"""What the evaluation's pictures share: fonts, the colour and the plain
words of each driving mode, and a text label that never overlaps another.

The same colour means the same mode in every picture (route map,
timeline, ablation bars), and the legend says it in words.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from PIL import ImageDraw, ImageFont

__all__ = [
    "DECISION_COLOUR",
    "INFRACTION_COLOUR",
    "INK",
    "MODE_ORDER",
    "Labels",
    "font",
    "mode_colour",
    "mode_words",
    "modes_in_order",
]

INK = (20, 20, 20)
INFRACTION_COLOUR = (235, 30, 30)
DECISION_COLOUR = (255, 90, 220)

_MODES: dict[str, tuple[tuple[int, int, int], str]] = {
    "e2e": ((0, 215, 225), "E2E planner drives"),
    "expert": ((0, 215, 225), "expert drives"),
    "protective_stop": ((255, 150, 0), "protective stop (fast system holds the car)"),
    "await_llm": ((255, 60, 200), "waiting for the LLM's decision"),
    "slow_exec": ((150, 90, 255), "slow system executes the LLM's decision"),
    "safe_stop": ((250, 230, 0), "safe stop (no fresh plan: brake)"),
    "late": ((150, 150, 150), "late control (the last command applied)"),
    "watchdog": ((110, 110, 110), "watchdog brake (no recent command)"),
}
MODE_ORDER: tuple[str, ...] = tuple(_MODES)
"""Modes in the order legends list them (the handoff's order)."""


def mode_colour(mode: str) -> tuple[int, int, int]:
    """The colour of ``mode`` (an arbiter mode, ``expert``, ``late``...)."""
    return _MODES.get(mode, ((230, 230, 230), ""))[0]


def mode_words(mode: str) -> str:
    """``mode`` in a few plain words; an arbiter mode's name follows in
    brackets, as logs and results spell it."""
    words = _MODES.get(mode, (None, ""))[1]
    if not words:
        return mode or "driver"
    if mode in ("expert", "late", "watchdog"):
        return words
    return f"{words} ({mode})"


def modes_in_order(modes: Iterable[str]) -> list[str]:
    """The distinct ``modes``, known ones in :data:`MODE_ORDER`, others after."""
    seen = list(dict.fromkeys(modes))
    known = [m for m in MODE_ORDER if m in seen]
    return known + [m for m in seen if m not in MODE_ORDER]


def font(size: int) -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    """Pillow's own font at ``size`` px (no font file needed)."""
    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError):  # a Pillow without FreeType: fixed small font
        return ImageFont.load_default()


Box = tuple[float, float, float, float]


class Labels:
    """Places text labels beside their marks without covering each other."""

    STROKE = 3

    def __init__(self, draw: ImageDraw.ImageDraw, face: Any) -> None:
        self.draw = draw
        self.font = face
        self.taken: list[Box] = []

    def size(self, text: str) -> tuple[float, float]:
        left, top, right, bottom = self.draw.textbbox(
            (0, 0), text, font=self.font, stroke_width=self.STROKE
        )
        return right - left, bottom - top

    def place(
        self, u: float, v: float, r_px: float, text: str, colour: tuple[int, int, int]
    ) -> Box:
        """Write ``text`` next to the mark at ``(u, v)`` of radius ``r_px``: the
        first free spot of right, left, above, below, then further up/down."""
        w, h = self.size(text)
        width, height = self.draw.im.size
        gap = r_px + 4
        spots = [
            (u + gap, v - h / 2),
            (u - gap - w, v - h / 2),
            (u - w / 2, v - gap - h),
            (u - w / 2, v + gap),
        ]
        for step in (1, 2, 3, 4, 5, 6):
            for side in (-1, 1):
                dv = side * step * (h + 2)
                spots += [(u + gap, v - h / 2 + dv), (u - gap - w, v - h / 2 + dv)]
        inside = [
            (x, y) for x, y in spots if 0 <= x <= width - w and 0 <= y <= height - h
        ] or [
            (
                min(max(0.0, spots[0][0]), width - w),
                min(max(0.0, spots[0][1]), height - h),
            )
        ]
        for x, y in inside:
            box = (x, y, x + w, y + h)
            if not any(_overlap(box, other) for other in self.taken):
                break
        else:
            x, y = inside[0]
        box = (x, y, x + w, y + h)
        self.taken.append(box)
        self.draw.text(
            (x, y),
            text,
            fill=colour,
            font=self.font,
            stroke_width=self.STROKE,
            stroke_fill=(0, 0, 0),
        )
        return box


def _overlap(a: Box, b: Box) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]
