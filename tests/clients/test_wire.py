"""The validators at the edge of the wire contract: what they refuse, with which words."""

from __future__ import annotations

import pytest

from flexstate_clients import wire


def _meta(**fields) -> bytes:
    msg = {"v": 1, "seq": 0, "t_capture_ns": 1, "shape": [2, 3], "dtype": "uint8", **fields}
    return wire.pack(msg)


def test_a_good_frame_passes() -> None:
    meta = wire.check_frame_meta(wire.frame_meta(7, 2**63 - 1, 2, 3), 6)
    assert (meta["seq"], meta["t_capture_ns"], meta["shape"]) == (7, 2**63 - 1, [2, 3])


@pytest.mark.parametrize("fields, words", [
    ({"seq": 2**63}, "seq="), ({"seq": -1}, "seq="), ({"seq": True}, "seq="),
    ({"t_capture_ns": 2**63}, "t_capture_ns="), ({"t_capture_ns": 2**64 - 1}, "t_capture_ns="),
    ({"t_capture_ns": -5}, "t_capture_ns="), ({"t_capture_ns": 1.5}, "t_capture_ns="),
    ({"shape": [2]}, "shape="), ({"shape": [0, 3]}, "shape="), ({"dtype": "uint16"}, "dtype="),
])
def test_frame_metadata_out_of_range_is_refused(fields: dict, words: str) -> None:
    with pytest.raises(wire.WireError, match=words):
        wire.check_frame_meta(_meta(**fields), 6)


def test_payload_size_must_match_the_shape() -> None:
    with pytest.raises(wire.WireError, match="does not match shape"):
        wire.check_frame_meta(_meta(), 5)


@pytest.mark.parametrize("fields, words", [
    ({"t_ns": 2**63}, "t_ns="), ({"t_ns": -1}, "t_ns="), ({"t_ns": "now"}, "t_ns="),
    ({"label": ""}, "label="), ({"label": "x" * 257}, "label="), ({"label": 3}, "label="),
    ({"episode": ""}, "episode="), ({"kind": "pause"}, "kind="),
])
def test_episode_messages_out_of_range_are_refused(fields: dict, words: str) -> None:
    msg = {"v": 1, "kind": "start", "episode": "e", "t_ns": 5, **fields}
    with pytest.raises(wire.WireError, match=words):
        wire.check_episode_msg(wire.pack(msg))


def test_an_episode_message_without_time_is_accepted() -> None:
    assert wire.check_episode_msg(wire.pack({"v": 1, "kind": "end", "episode": "e"}))["episode"] == "e"


def test_a_good_outcome_passes_with_or_without_its_time() -> None:
    assert wire.check_outcome(wire.outcome_msg("ep-1", "success", 5)) == {
        "v": 1, "episode": "ep-1", "label": "success", "t_ns": 5}
    assert wire.check_outcome(wire.outcome_msg("ep-1", "x" * 256))["label"] == "x" * 256
    assert wire.Keys("p", "c").outcome == "p/c/outcome"


@pytest.mark.parametrize("fields, words", [
    ({"label": ""}, "label="), ({"label": "x" * 257}, "label="), ({"label": 3}, "label="),
    ({"label": None}, "label="), ({"episode": ""}, "episode="), ({"episode": "e" * 257}, "episode="),
    ({"episode": 7}, "episode="), ({"t_ns": -1}, "t_ns="), ({"t_ns": 2**63}, "t_ns="),
    ({"t_ns": True}, "t_ns="), ({"v": 2}, "schema version"),
])
def test_outcomes_out_of_range_are_refused(fields: dict, words: str) -> None:
    msg = {"v": 1, "episode": "e", "label": "success", **fields}
    with pytest.raises(wire.WireError, match=words):
        wire.check_outcome(wire.pack(msg))


def test_the_validators_raise_only_wire_errors() -> None:
    """The clients catch WireError around every decode: anything else would end them."""
    import msgpack
    from hypothesis import given, settings
    from hypothesis import strategies as st

    scalars = st.one_of(st.none(), st.booleans(), st.integers(min_value=-(2**63), max_value=2**64 - 1),
                        st.floats(allow_nan=True), st.text(max_size=6), st.binary(max_size=6))
    values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=3)
                          | st.dictionaries(st.text(max_size=4), inner, max_size=3), max_leaves=8)
    fields = ["v", "cam", "episode", "frame", "seq", "kind", "reason", "action", "probability",
              "posterior", "actions", "log_likelihood", "state_posterior", "decision", "counters",
              "config", "model_id", "uptime_s", "t_capture_ns", "t_publish_ns", "n_processed", "label",
              "t_ns"]
    maps = st.dictionaries(st.sampled_from(fields), st.one_of(st.just(1), values), max_size=len(fields))
    checks = [wire.check_belief, wire.check_decision, wire.check_status, wire.check_episode_msg,
              wire.check_outcome]

    @settings(max_examples=400, deadline=None)
    @given(msg=st.one_of(maps, values), raw=st.binary(max_size=12))
    def run(msg, raw) -> None:
        for data in (msgpack.packb(msg, use_bin_type=True), raw):
            for check in checks:
                try:
                    check(data)
                except wire.WireError:
                    pass

    run()


def test_what_the_validators_pass_the_views_can_show() -> None:
    """A belief or decision that passes its check is drawn by ``flexstate sub`` and the demo
    without an exception (a foreign publisher on the key must not end them)."""
    import msgpack
    from hypothesis import given, settings
    from hypothesis import strategies as st

    from flexstate_clients._view import Style, format_belief, format_decision

    packable = st.integers(min_value=-(2**63), max_value=2**64 - 1)   # what msgpack carries
    anything = st.one_of(st.none(), st.booleans(), packable, st.floats(allow_nan=True),
                         st.text(max_size=6), st.lists(packable, max_size=2))
    num = st.one_of(st.integers(-5, 5), st.floats(allow_nan=True, allow_infinity=True))
    prob = st.one_of(st.floats(0, 1), st.floats(0, 1), st.floats(0, 1), num, anything)
    good_belief = st.fixed_dictionaries({
        "v": st.just(1), "cam": st.text(max_size=4), "episode": st.text(max_size=4),
        "frame": st.integers(0, 10**6), "seq": st.integers(0, 10**6),
        "t_capture_ns": st.integers(0, 2**62), "t_publish_ns": st.integers(0, 2**62),
        "missing": st.booleans(), "map_state": st.integers(0, 12),
        "state_posterior": st.lists(prob, min_size=1, max_size=3),
        "actions": st.lists(st.one_of(st.text(max_size=4), anything), min_size=2, max_size=2),
        "log_likelihood": st.lists(num, min_size=2, max_size=2),
        "posterior": st.lists(prob, min_size=2, max_size=2),
        "decision": st.one_of(st.none(), anything, st.fixed_dictionaries(
            {"action": st.one_of(st.text(max_size=4), anything), "probability": st.one_of(num, anything),
             "frame": st.one_of(packable, anything)}))})
    good_decision = st.fixed_dictionaries({
        "v": st.just(1), "cam": st.text(max_size=4), "episode": st.text(max_size=4),
        "kind": st.sampled_from(["early", "final"]), "n_processed": st.integers(0, 99),
        "t_publish_ns": st.integers(0, 2**62),
        "posterior": st.dictionaries(st.one_of(st.text(max_size=3), packable), prob, max_size=2),
        "action": st.one_of(st.none(), st.text(max_size=4), anything),
        "probability": st.one_of(num, anything), "latency_ms": st.one_of(num, anything),
        "frame": st.one_of(packable, anything), "first_frame": st.one_of(packable, anything),
        "label": st.one_of(st.none(), st.text(max_size=4), anything)})

    def one_field_wrong(good):
        # Well-formed, or with one field replaced by anything: the checks past the first are reached.
        return st.one_of(good, good.flatmap(lambda m: st.tuples(st.sampled_from(sorted(m)), anything).map(
            lambda kv: {**m, kv[0]: kv[1]})))

    shown = [0, 0]

    # Derandomized: the same 500 cases every run, so the reach below is a fixed fact.
    @settings(max_examples=500, deadline=None, derandomize=True)
    @given(b=one_field_wrong(good_belief), d=one_field_wrong(good_decision))
    def run(b, d) -> None:
        for msg, check, fmt, i in ((b, wire.check_belief, format_belief, 0),
                                   (d, wire.check_decision, format_decision, 1)):
            try:
                checked = check(msgpack.packb(msg, use_bin_type=True))
            except wire.WireError:
                continue
            for style in (Style(), Style(color=True, unicode=True)):
                assert isinstance(fmt(checked, style), str)
            shown[i] += 1

    run()
    assert min(shown) >= 5          # the generator does reach past the checks


def _belief(**fields) -> dict:
    return {"v": 1, "cam": "c", "episode": "e", "frame": 0, "seq": 0, "t_capture_ns": 1,
            "t_publish_ns": 2, "missing": False, "map_state": 0, "state_posterior": [1.0],
            "actions": ["a", "b"], "log_likelihood": [-1.0, -2.0], "posterior": [0.7, 0.3],
            "decision": None, **fields}


def _decision(**fields) -> dict:
    return {"v": 1, "cam": "c", "episode": "e", "kind": "final", "action": "a", "probability": 0.7,
            "posterior": {"a": 0.7, "b": 0.3}, "frame": 3, "n_processed": 4, "t_publish_ns": 5,
            **fields}


def _status(**fields) -> dict:
    counters = dict.fromkeys(wire.COUNTERS, 0)
    return {"v": 1, "cam": "c", "uptime_s": 1.0, "model_id": "m", "actions": ["a"], "config": {},
            "source": {}, "episode": None, "counters": counters, **fields}


def test_the_good_messages_pass() -> None:
    assert wire.check_belief(wire.pack(_belief()))["posterior"] == [0.7, 0.3]
    assert wire.check_decision(wire.pack(_decision()))["action"] == "a"
    assert wire.check_status(wire.pack(_status()))["cam"] == "c"


@pytest.mark.parametrize("check, msg", [
    (wire.check_frame_meta, {"v": 1, "seq": 0, "t_capture_ns": 1, "shape": [True, True], "dtype": "uint8"}),
    (wire.check_frame_meta, {"v": 1, "seq": 0, "t_capture_ns": 1, "shape": [1, True], "dtype": "uint8"}),
    (wire.check_frame_meta, {"v": True, "seq": 0, "t_capture_ns": 1, "shape": [1, 1], "dtype": "uint8"}),
    (wire.check_episode_msg, {"v": True, "kind": "start", "episode": "e"}),
    (wire.check_belief, _belief(v=True)),
    (wire.check_belief, _belief(posterior=[True, False])),
    (wire.check_belief, _belief(state_posterior=[True])),
    (wire.check_belief, _belief(frame=True)),
    (wire.check_belief, _belief(decision={"action": "a", "probability": 1.0, "frame": False})),
    (wire.check_decision, _decision(posterior={"a": True})),
    (wire.check_decision, _decision(n_processed=True)),
    (wire.check_status, _status(counters={**dict.fromkeys(wire.COUNTERS, 0), "received": True})),
    (wire.check_status, _status(uptime_s=False)),
])
def test_booleans_are_not_integers(check, msg: dict) -> None:
    # msgpack has a boolean type; Python's bool is an int, so isinstance(True, int) let
    # shape [true, true] through to a 1-byte frame that ended `flexstate record`.
    data = wire.pack(msg)
    with pytest.raises(wire.WireError):
        check(data, 1) if check is wire.check_frame_meta else check(data)


@pytest.mark.parametrize("check, msg", [
    (wire.check_belief, {**_belief(), b"extra": 1}),
    (wire.check_belief, _belief(decision={b"action": "a"})),
    (wire.check_belief, _belief(extra={"deep": {b"k": 1}})),
    (wire.check_decision, _decision(posterior={b"a": 1.0})),
    (wire.check_decision, _decision(extra=[{b"k": 1}])),
    (wire.check_status, _status(config={b"stride": 1})),
    (wire.check_status, _status(counters={**dict.fromkeys(wire.COUNTERS, 0), "bad_reasons": {b"x": 1}})),
    (wire.check_episode_msg, {"v": 1, "kind": "start", "episode": "e", "x": {b"k": 0}}),
])
def test_maps_take_string_keys_only_at_every_level(check, msg: dict) -> None:
    # A bytes key passed the checks and then ended `sub --json` and `query` in json.dumps.
    with pytest.raises(wire.WireError, match="not a string"):
        check(wire.pack(msg))


def test_what_passes_a_check_is_json() -> None:
    """The clients print checked messages with json.dumps: any msgpack map either fails its
    check with a WireError or dumps (the fuzz finds the bytes-key crash without the check)."""
    import json

    from hypothesis import given, settings
    from hypothesis import strategies as st

    keys = st.one_of(st.text(max_size=3), st.binary(max_size=3))
    leaves = st.one_of(st.none(), st.booleans(), st.integers(0, 9), st.floats(0, 1), st.text(max_size=3))
    values = st.recursive(leaves, lambda inner: st.lists(inner, max_size=2)
                          | st.dictionaries(keys, inner, max_size=2), max_leaves=6)
    cases = [(_belief, wire.check_belief, ["decision", "extra", "cam"]),
             (_decision, wire.check_decision, ["posterior", "extra", "label"]),
             (_status, wire.check_status, ["config", "source", "episode", "extra"])]

    @settings(max_examples=300, deadline=None, derandomize=True)
    @given(which=st.integers(0, 2), field=st.integers(0, 3), value=values)
    def run(which, field, value) -> None:
        make, check, names = cases[which]
        msg = make(**{names[field % len(names)]: value})
        try:
            checked = check(wire.pack(msg))
        except wire.WireError:
            return
        json.dumps(checked, default=str)

    run()


NAN, INF = float("nan"), float("inf")


@pytest.mark.parametrize("check, msg", [
    (wire.check_decision, _decision(probability=NAN)),
    (wire.check_decision, _decision(probability=INF)),
    (wire.check_decision, _decision(probability=1.5)),
    (wire.check_decision, _decision(latency_ms=NAN)),
    (wire.check_decision, _decision(latency_ms=-INF)),
    (wire.check_decision, _decision(t_capture_ns=-1)),
    (wire.check_belief, _belief(decision={"action": "a", "probability": NAN, "frame": 1})),
    (wire.check_belief, _belief(decision={"action": "a", "probability": INF, "frame": 1})),
    (wire.check_belief, _belief(log_likelihood=[INF, -1.0])),
    (wire.check_belief, _belief(log_likelihood=[NAN, -1.0])),
    (wire.check_belief, _belief(posterior=[NAN, 0.3])),
    (wire.check_belief, _belief(t_capture_ns=-5)),
    (wire.check_belief, _belief(t_receive_ns=2**63)),
    (wire.check_status, _status(uptime_s=NAN)),
    (wire.check_status, _status(uptime_s=INF)),
    (wire.check_status, _status(uptime_s=-1.0)),
])
def test_non_finite_numbers_are_refused_at_the_door(check, msg: dict) -> None:
    # One NaN probability passed the decision check and then ended every page of the live
    # view (json allow_nan=False): probabilities, latencies and times are finite or refused.
    with pytest.raises(wire.WireError):
        check(wire.pack(msg))


def test_minus_infinity_is_still_a_log_likelihood() -> None:
    # A path the model rules out: -inf is a real log-likelihood and must pass.
    assert wire.check_belief(wire.pack(_belief(log_likelihood=[-INF, -1.0])))["log_likelihood"][0] == -INF
