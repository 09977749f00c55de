"""The demo's closing table: a verdict for each decision, early and final."""

from __future__ import annotations

from flexstate_clients.demo import summary_table


def _seq(name, label, early, final, frame=282):
    return {"name": name, "label": label, "decision": early or final, "decision_kind": "early" if early else "final",
            "decision_frame": frame if early else 383, "frames": 384, "final_decision": final,
            "correct": (early or final) == label if label else None}


def test_an_early_failure_and_a_final_success_get_a_verdict_each() -> None:
    report = {"sequences": [_seq("a", "success", "failure", "success"), _seq("b", "failure", None, "failure"),
                            _seq("c", None, "success", "success")],
              "accuracy": 0.5, "final_accuracy": 1.0, "latency_ms": {"n": 0}, "rate": {}, "sent": 1152,
              "accounted": True, "processed": 384, "decimated": 768, "dropped": 0, "rejected": 0}
    lines = summary_table(report).splitlines()
    header = lines[0].split()
    assert header == ["sequence", "label", "early", "decision", "at", "frame", "of", "right", "final", "right"]
    rows = {line.split()[0]: line.split() for line in lines[2:5]}
    # Before: one "right" column, "yes" for sequence a (the final answer) beside its wrong early one.
    assert rows["a"] == ["a", "success", "failure", "282", "384", "NO", "success", "yes"]
    assert rows["b"] == ["b", "failure", "-", "384", "-", "failure", "yes"]
    assert rows["c"][-3:] == ["-", "success", "-"]          # no label: no verdict
