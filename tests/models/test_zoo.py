"""The shipped default models: they load, are flexstate's own method at its presets, and
classify a freshly simulated sequence of their own scenario."""

import numpy as np
import pytest

from flexstate.config import flex_preset
from flexstate.persist import load_model
from flexstate.sim import dynamic, static
from flexstate.zoo import available, default_model_path


def test_both_scenarios_are_shipped_with_cards():
    assert {"dynamic", "static"} <= set(available())
    for name in ("dynamic", "static"):
        card = default_model_path(name).with_suffix(".md").read_text()
        assert "Measured accuracy" in card and "bench/make_zoo.sh" in card


def test_shipped_dynamic_model_is_flex_at_its_preset():
    model = load_model(default_model_path("dynamic"))
    assert model.method == "flex"
    assert model.config == flex_preset("dynamic").replace(polarity=model.config.polarity)
    assert model.meta["frame_shape"] == [256, 256]
    est = model.meta["estimates"]
    assert est["target_precision"] == 0.9 and 0.0 <= est["fired"] <= 1.0


def test_shipped_static_model_is_the_event_reader_train_chose():
    """On its simulated training data (two lab setups) the fold-event reader won out of fold,
    so `flexstate train --preset static` served it: every frame, final decisions only."""
    from flexstate.events import CHOOSE_AT

    model = load_model(default_model_path("static"))
    assert model.method == "events" and model.stride == 1
    est = model.meta["estimates"]
    assert est["loo_balanced_accuracy"] >= CHOOSE_AT and model.meta["counts"] == {"bad_fold": 12, "good_fold": 12}
    assert model.meta["frame_shape"] == [256, 256]


def test_dynamic_model_classifies_a_fresh_simulation():
    model = load_model(default_model_path("dynamic"))
    assert set(model.actions) == {"success", "failure"}
    params = dynamic.DynamicParams.sample(np.random.default_rng(123), scene_seed=99)
    frames, outcome = dynamic.simulate_sequence(params, np.random.default_rng(1))
    res = model.classify_frames(frames[:: model.stride])
    assert res.action in model.actions
    assert sum(res.posterior.values()) == pytest.approx(1.0)
    assert res.trace.shape == (len(frames[:: model.stride]), 2)
    assert np.isfinite(res.log_likelihood).all()     # real frames: no missing-evidence collapse


def test_static_model_classifies_a_fresh_simulation():
    model = load_model(default_model_path("static"))
    assert set(model.actions) == {"good_fold", "bad_fold"}
    params = static.StaticParams.sample(np.random.default_rng(5), "bad_fold", scene_seed=99)
    frames, facts = static.simulate_sequence(params, np.random.default_rng(2))
    res = model.classify_frames(frames[:: model.stride])
    assert res.action in model.actions and np.isfinite(res.log_likelihood).all()
