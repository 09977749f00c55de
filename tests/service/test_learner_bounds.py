"""The daemon's learner without the daemon (real files, real wire messages, its own thread):
1,000 told outcomes write the learnt file once a batch, the kept set stays capped per action
with the trained episodes kept, and outcomes for unknown episodes are bounded in number and
age with every one counted; the viewer role may read episodes and outcomes."""

from __future__ import annotations

from daemon_helpers import wait_until
from synthetic import recorded, train_tiny_model

from flexstate.io.persist import load_model, save_model
from flexstate_clients import wire
from flexstate_service.learner import Learner
from flexstate_service.security import access_control
from synth import ellipse_sequence


def _wait(pred, timeout: float = 60.0) -> None:
    wait_until(pred, timeout, "the learner")


def test_a_thousand_outcomes_are_written_once_a_batch_and_the_kept_set_is_capped(tmp_path) -> None:
    model = train_tiny_model()
    start = tmp_path / "start.flexmodel"
    save_model(model, start)
    out = tmp_path / "learnt.flexmodel"
    learner = Learner(load_model(start), learn_to=out, model_path=start, refit_every=0, keep_per_action=50,
                      write_every=100, write_s=3600.0)
    base = {a: recorded(model, ellipse_sequence(a, 40, seed=77 + i)) for i, a in enumerate(("widen", "heighten"))}
    learner.start()
    n = 1000
    for i in range(n):
        action = ("widen", "heighten")[i % 2]
        data = {k: v.copy() for k, v in base[action].items()}
        data["sh"] = data["sh"] + 1e-4 * (i + 1)          # another episode's numbers, the same motion
        learner.episode_opened(f"e{i}")
        learner.episode_closed(f"e{i}", data)
        learner.offer_wire(wire.pack({"v": 1, "episode": f"e{i}", "label": action}))
        if i % 100 == 99:
            _wait(lambda: learner.status()["idle"])
    _wait(lambda: learner.status()["learnt"] + learner.status()["rejected"] == n)
    st = learner.status()
    assert st["learnt"] == n and st["rejected"] == 0, st["rejected_reasons"]
    assert st["written"] == n // 100, st                  # once a batch, never once an outcome
    learner.stop()
    assert learner.status()["written"] == n // 100        # nothing left unwritten at the stop
    kept = load_model(out)
    assert kept.training.counts(online_only=True) == {"heighten": 50, "widen": 50}
    assert kept.training.counts() == {"heighten": 54, "widen": 54}    # the 8 trained ones stay
    assert st["kept_dropped"] == n - 100
    # The file the learner replaced nothing of: start is untouched; no refit, no version.
    assert load_model(start).model_id == model.model_id and st["versions"] == []


def test_outcomes_for_unknown_episodes_are_capped_and_expire_without_the_learner_thread() -> None:
    now = [0.0]
    learner = Learner(train_tiny_model(), max_waiting=4096, unknown_grace_s=1.0, clock=lambda: now[0])
    n = 50_000
    for i in range(n):                  # no learner thread at all: a refit could be holding it
        learner.offer_wire(wire.pack({"v": 1, "episode": f"nobody-{i}", "label": "widen"}))
        if i % 10_000 == 9_999:
            now[0] += 0.5
    st = learner.status()
    assert st["waiting_outcomes"] <= 4096
    now[0] += 1.0
    learner.offer_wire(wire.pack({"v": 1, "episode": "late", "label": "widen"}))   # expires the rest
    st = learner.status()
    reasons = st["rejected_reasons"]
    assert st["waiting_outcomes"] == 1 and reasons["waiting_full"] > 0
    assert reasons["unknown_episode"] + reasons["waiting_full"] == n      # every one counted
    # A label outside the model's actions (the default of --learn-actions) is refused.
    learner.offer_wire(wire.pack({"v": 1, "episode": "typo", "label": "sucess"}))
    assert learner.status()["rejected_reasons"]["label_not_allowed"] == 1
    assert st["outcomes"] == n + 1


def test_the_viewer_may_read_episodes_and_outcomes_but_never_send_them() -> None:
    acl = access_control("p")
    policy = next(p for p in acl["policies"] if p["subjects"] == ["viewer"])
    rules = [r for r in acl["rules"] if r["id"] in policy["rules"]]

    def allowed(flow: str, message: str) -> set[str]:
        return {k for r in rules if flow in r["flows"] and message in r["messages"] for k in r["key_exprs"]}

    assert {"p/*/episode", "p/*/outcome"} <= allowed("egress", "put")
    assert allowed("ingress", "put") == set()
