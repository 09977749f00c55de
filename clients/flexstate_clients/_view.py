"""Terminal rendering of beliefs and decisions, shared by ``sub``, ``replay`` and ``demo``.

One compact line per belief: the per-action posteriors as bars, the most probable action
in bold; a decision is one highlighted line. Colour only when the stream is a terminal.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from typing import Any, TextIO

__all__ = ["Style", "bar", "format_belief", "format_decision", "format_table"]

_EIGHTHS = " ▏▎▍▌▋▊▉"


@dataclass(frozen=True)
class Style:
    """How to draw: ANSI colours and Unicode bars, each only where the stream takes them."""

    color: bool = False
    unicode: bool = True

    @classmethod
    def for_stream(cls, stream: TextIO, color: bool | None = None) -> Style:
        if color is None:
            color = bool(getattr(stream, "isatty", lambda: False)()) and "NO_COLOR" not in os.environ
        enc = (getattr(stream, "encoding", None) or sys.getdefaultencoding() or "").lower()
        return cls(color=color, unicode="utf" in enc)

    def _sgr(self, text: str, code: str) -> str:
        return f"\033[{code}m{text}\033[0m" if self.color else text

    def bold(self, text: str) -> str:
        return self._sgr(text, "1")

    def dim(self, text: str) -> str:
        return self._sgr(text, "2")

    def good(self, text: str) -> str:
        return self._sgr(text, "1;32")

    def bad(self, text: str) -> str:
        return self._sgr(text, "1;31")

    def highlight(self, text: str) -> str:
        return self._sgr(text, "1;30;43")


def bar(p: float, width: int, style: Style = Style()) -> str:
    """A bar of ``width`` cells filled to fraction ``p`` (eighth-cell resolution in Unicode)."""
    p = min(1.0, max(0.0, float(p))) if p == p else 0.0  # NaN draws as empty
    if not style.unicode:
        full = round(p * width)
        return "#" * full + "." * (width - full)
    eighths = round(p * width * 8)
    full, part = divmod(eighths, 8)
    text = "█" * full + (_EIGHTHS[part] if part else "")
    return text + "·" * (width - len(text))


# Frame numbers, said one way each: a belief's ``frame`` is the source's frame number, equal
# to its ``seq``, shown as ``seq N``; "frame" means the frame within the episode only (a
# decision's ``frame - first_frame``), as the view and replay's ``decision_frame`` count it.

def _decision_tag(decision: Any) -> str:
    """The decision a belief carries: its action and the ``seq`` it was made at (a belief
    carries no ``first_frame``: the frame within the episode is the decision line's)."""
    if isinstance(decision, dict) and "action" in decision:
        return f"-> {decision['action']} at seq {decision.get('frame', '?')}"
    return ""


def format_belief(msg: dict[str, Any], style: Style = Style(), width: int = 10) -> str:
    """One line: camera, episode, ``seq N`` (the source's frame number, the belief's ``seq``
    and ``frame``), ``state S`` (the most probable state, ``-`` without evidence), a bar per
    action, the decision so far."""
    actions = list(msg.get("actions") or [])
    posterior = list(msg.get("posterior") or [])
    best = max(range(len(posterior)), key=posterior.__getitem__) if posterior else -1
    parts = []
    for i, (name, p) in enumerate(zip(actions, posterior, strict=False)):
        cell = f"{name} {bar(p, width, style)} {p:4.2f}"
        parts.append(style.bold(cell) if i == best else cell)
    state = "-" if msg.get("missing") else msg.get("map_state", "?")
    seq = msg.get("seq", msg.get("frame", "?"))
    head = f"{msg.get('cam', '?')} {msg.get('episode', '?')} seq {seq!s:>6} state {state!s:>3}"
    if msg.get("missing"):
        head += style.dim(" (no evidence)")
    tag = _decision_tag(msg.get("decision"))
    return "  ".join([head, " | ".join(parts)] + ([style.bold(tag)] if tag else []))


def format_decision(msg: dict[str, Any], style: Style = Style()) -> str:
    """A highlighted line for an early or final decision, checked against its label if any."""
    kind = str(msg.get("kind", "?")).upper()
    action = msg.get("action", "?")
    if action is None:  # a final decision of an episode in which no frame was scored
        action = "none (no frame scored)"
    prob = msg.get("probability")
    prob_s = f"p={prob:.3f}" if isinstance(prob, int | float) else "p=?"
    lat = msg.get("latency_ms")
    lat_s = f", {lat:.2f} ms" if isinstance(lat, int | float) else ""
    frame, first = msg.get("frame"), msg.get("first_frame")
    # ``frame`` is the source's frame number (a seq); first_frame says where the episode began.
    if isinstance(frame, int) and isinstance(first, int):
        where = f" at frame {frame - first} of the episode, seq {frame}"
    elif frame is not None:
        where = f" at seq {frame}"
    else:
        where = ""      # no frame scored: made at no frame
    text = (f"{kind:<5} decision {msg.get('cam', '?')} {msg.get('episode', '?')}: "
            f"{action} {prob_s}{where} "
            f"(after {msg.get('n_processed', '?')} processed{lat_s})")
    line = style.highlight(f" {text} ")
    label = msg.get("label")
    if label is not None:
        verdict = style.good("right") if label == action else style.bad("wrong")
        line += f"  label {label}: {verdict}"
    return line


def format_table(headers: list[str], rows: list[list[Any]]) -> str:
    """A plain left-aligned text table (numbers right-aligned)."""
    cells = [[("" if c is None else str(c)) for c in row] for row in rows]
    widths = [max([len(h)] + [len(r[i]) for r in cells]) for i, h in enumerate(headers)]
    numeric = [all(_is_number(r[i]) for r in rows if r[i] is not None) and rows for i in range(len(headers))]

    def line(row: list[str]) -> str:
        return "  ".join(c.rjust(w) if numeric[i] else c.ljust(w)
                         for i, (c, w) in enumerate(zip(row, widths, strict=True))).rstrip()

    out = [line(headers), "  ".join("-" * w for w in widths)]
    out += [line(r) for r in cells]
    return "\n".join(out)


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)
