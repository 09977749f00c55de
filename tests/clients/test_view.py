"""The terminal rendering of beliefs and decisions."""

from __future__ import annotations

import io

from flexstate_clients._view import Style, bar, format_belief, format_decision, format_table

PLAIN = Style(color=False, unicode=True)


def test_bar_fills_in_proportion_with_eighth_cells() -> None:
    assert bar(0.75, 8, PLAIN) == "██████··"
    assert bar(0.0, 4, PLAIN) == "····"
    assert bar(1.0, 4, PLAIN) == "████"
    assert bar(1 / 16, 2, PLAIN) == "▏·"        # an eighth of a cell
    assert bar(0.25, 2, PLAIN) == "▌·"          # half a cell
    assert bar(1.7, 3, PLAIN) == "███"          # clipped, never longer than the width
    assert bar(float("nan"), 3, PLAIN) == "···"
    assert bar(0.5, 4, Style(unicode=False)) == "##.."


def test_belief_line_shows_every_action_and_marks_the_most_probable() -> None:
    msg = {"cam": "cam0", "episode": "ep1", "frame": 42, "map_state": 3, "missing": False,
           "actions": ["fold_ok", "fold_fail"], "posterior": [0.25, 0.75],
           "decision": {"action": "fold_fail", "probability": 0.9, "frame": 40}}
    line = format_belief(msg, PLAIN, width=4)
    assert "fold_ok █··· 0.25" in line and "fold_fail ███· 0.75" in line
    assert "ep1" in line and "seq     42" in line and "-> fold_fail at seq 40" in line
    assert "frame" not in line     # the belief's frame is the source's number, its seq: said once
    coloured = format_belief(msg, Style(color=True), width=4)
    assert "\033[1mfold_fail ███· 0.75\033[0m" in coloured   # the leader in bold
    assert "\033[1mfold_ok" not in coloured


def test_missing_evidence_is_said() -> None:
    msg = {"cam": "c", "episode": "e", "frame": 1, "map_state": 2, "missing": True,
           "actions": ["a"], "posterior": [1.0]}
    assert "no evidence" in format_belief(msg, PLAIN)


def test_decision_line_checks_the_label() -> None:
    msg = {"cam": "cam0", "episode": "e", "kind": "early", "action": "fold_ok",
           "probability": 0.93, "frame": 87, "n_processed": 30, "latency_ms": 1.25}
    text = format_decision({**msg, "label": "fold_ok"}, PLAIN)
    assert "EARLY" in text and "fold_ok p=0.930 at seq 87 (after" in text and "right" in text
    assert "wrong" in format_decision({**msg, "label": "fold_fail"}, PLAIN)
    assert "label" not in format_decision(msg, PLAIN)
    # With the episode's first frame: the frame within the episode, and the seq it was.
    assert "at frame 7 of the episode, seq 87 (after" in format_decision({**msg, "first_frame": 80}, PLAIN)
    empty = {**msg, "kind": "final", "action": None, "probability": None, "frame": None}
    assert "FINAL decision cam0 e: none (no frame scored) p=? (after" in format_decision(empty, PLAIN)


def test_style_colours_only_terminals() -> None:
    class Tty(io.StringIO):
        encoding = "utf-8"

        def isatty(self) -> bool:
            return True

    assert not Style.for_stream(io.StringIO()).color
    assert Style.for_stream(Tty()).color or "NO_COLOR" in __import__("os").environ
    assert Style.for_stream(Tty(), color=False).color is False


def test_table_aligns_columns() -> None:
    text = format_table(["name", "n"], [["a", 1], ["bbb", 22]])
    rows = text.splitlines()
    assert rows[0].split() == ["name", "n"]
    assert rows[2] == "a      1" and rows[3] == "bbb   22"


def test_belief_line_labels_its_numbers() -> None:
    # The columns were "f    42 s  3": a reader had to guess what f and s stood for.
    msg = {"cam": "cam0", "episode": "ep1", "frame": 42, "map_state": 3, "missing": False,
           "actions": ["a", "b"], "posterior": [0.5, 0.5]}
    assert format_belief(msg, PLAIN).startswith("cam0 ep1 seq     42 state   3  ")
    assert format_belief({**msg, "seq": 42}, PLAIN).startswith("cam0 ep1 seq     42 ")
    assert "state   -" in format_belief({**msg, "missing": True}, PLAIN)
