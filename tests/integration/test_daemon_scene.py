"""A new scene through a real daemon: its episodes get no early decision (beliefs and the final
decision say ``novel_scene``, the final answer still comes); eight honest outcomes told over
``flexstate replay --feedback`` pass the refit gate and make it a known scene, whose next
episode decides early again; told the swapped outcomes, the gate refuses that refit and the
scene stays novel."""

from __future__ import annotations

from daemon_helpers import (
    Collector,
    another_setup,
    ellipse_sequence,
    replay_feedback,
    send_sequence,
)

from flexstate.io.persist import load_model
from synth import write_video

N_FRAMES = 40


def _replay_setup(d, tmp_path, swap: bool) -> None:
    """Eight episodes of the new setup replayed to the daemon with their outcomes (swapped:
    each told as the other action), all learnt."""
    root = tmp_path / ("swapped" if swap else "setup")
    for i in range(8):
        action = ("widen", "heighten")[i % 2]
        told = ("heighten", "widen")[i % 2] if swap else action
        (root / told).mkdir(parents=True, exist_ok=True)
        write_video(root / told / f"s{i}.avi", another_setup(ellipse_sequence(action, N_FRAMES, seed=7000 + i)))
    assert replay_feedback(d, root, tmp_path)["learning"]["learnt"] == 8


def test_a_new_scene_is_unknown_early_until_told_outcomes_make_it_known(daemon_factory, tmp_path) -> None:
    from synthetic import train_tiny_flex_model

    model_path = tmp_path / "tiny-flex.flexmodel"
    model = train_tiny_flex_model(model_path)
    out = tmp_path / "learnt.flexmodel"
    d = daemon_factory("--learn-to", str(out), "--refit-every", "8", model_path=model_path)
    col = Collector()
    with d.session() as s:
        col.subscribe(s, d.keys)
        _replay_setup(d, tmp_path, swap=False)
        # Before the refit: no early decision in the new setup, the reason on every belief.
        finals = [x for x in col.decisions if x["kind"] == "final"]
        assert len(finals) == 8 and all(x["unknown_reason"] == "novel_scene" for x in finals), finals
        assert all(x["action"] in ("widen", "heighten") for x in finals)
        assert not [x for x in col.decisions if x["kind"] == "early"]
        ep = finals[0]["episode"]
        assert all(b["novel"] and b["unknown_reason"] == "novel_scene" for b in col.beliefs_of(ep))
        st = d.wait_status(s, lambda st: st["learning"]["refits"] + st["learning"]["refits_refused"] >= 1
                           and st["learning"]["unwritten"] == 0, timeout=90)
        assert st["learning"]["refits"] == 1, (st["learning"], d.log()[-3000:])
        # After it: the setup is known, its next episode decides early.
        send_sequence(s, d.keys, another_setup(ellipse_sequence("widen", N_FRAMES, seed=7100)), "after")
        final = col.wait_final("after", timeout=20)
        assert final is not None and "unknown_reason" not in final, final
        early = [x for x in col.decisions if x["kind"] == "early" and x["episode"] == "after"]
        assert early and early[0]["action"] == "widen", col.decisions[-3:]
        assert not any(b.get("unknown_reason") for b in col.beliefs_of("after"))
    assert d.stop() == 0
    learnt = load_model(out)
    assert len(learnt.scene.X_) == len(model.scene.X_) + 8 and len(learnt.scene_pending) == 0


def test_an_adaptation_taught_wrong_outcomes_is_refused_by_the_gate_and_the_scene_stays_novel(
        daemon_factory, tmp_path) -> None:
    """The same new setup told the swapped outcomes: the refit that would make it known is
    worse on the trusted training episodes, the gate refuses it (not served, counted), and the
    setup's next episode is still refused an early decision."""
    from synthetic import train_tiny_flex_model

    model_path = tmp_path / "tiny-flex.flexmodel"
    train_tiny_flex_model(model_path)
    d = daemon_factory("--learn-to", str(tmp_path / "learnt.flexmodel"), "--refit-every", "8",
                       model_path=model_path)
    col = Collector()
    with d.session() as s:
        col.subscribe(s, d.keys)
        _replay_setup(d, tmp_path, swap=True)
        st = d.wait_status(s, lambda st: st["learning"]["refits"] + st["learning"]["refits_refused"] >= 1,
                           timeout=90)
        assert st["learning"]["refits"] == 0 and st["learning"]["refits_refused"] == 1, st["learning"]
        send_sequence(s, d.keys, another_setup(ellipse_sequence("widen", N_FRAMES, seed=7100)), "after")
        final = col.wait_final("after", timeout=20)
        assert final is not None and final.get("unknown_reason") == "novel_scene", final
        assert not [x for x in col.decisions if x["kind"] == "early"]
    assert d.stop() == 0
