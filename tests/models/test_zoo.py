"""The shipped default models: they load, are flexstate's own method at its presets, and
classify a freshly simulated sequence of their own scenario."""

import numpy as np
import pytest

from flexstate.config import flex_preset
from flexstate.io.persist import load_model
from flexstate.io.zoo import available, default_model_path
from flexstate.sim import dynamic, static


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
    from flexstate.methods.events.events import CHOOSE_AT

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


def _model_files():
    """Every model file the repository ships or keeps: the zoo's and any checked into tests/."""
    from pathlib import Path

    from flexstate.io.zoo import ZOO_DIR

    tests = Path(__file__).resolve().parents[1]
    return sorted(ZOO_DIR.glob("*.flexmodel")) + sorted(tests.rglob("*.flexmodel"))


@pytest.mark.parametrize("path", _model_files(), ids=lambda p: p.name)
def test_every_kept_model_file_loads_through_the_registry_and_classifies(path):
    """Model files store a method's name and arrays, never a class or module path: they load
    whatever the modules are called (the layout moved them all) and classify."""
    from flexstate.methods.method import registry

    raw = path.read_bytes()
    assert b"flexstate." not in raw                                 # no module path inside ...
    assert not [c for c in registry().values() if c.__name__.encode() in raw]   # ... nor a class name
    model = load_model(path)
    assert type(model) is registry()[model.method]
    h, w = model.meta["frame_shape"]
    frames = np.random.default_rng(0).integers(0, 256, (24 * model.stride, h, w), dtype=np.uint8)
    res = model.classify_frames(frames[:: model.stride])
    assert res.action in (*model.actions, "unknown")
    assert sum(res.posterior.values()) == pytest.approx(1.0)


def test_the_zoo_is_the_package_data_that_ships():
    """pyproject's package-data names the zoo's package, so an installed flexstate has its models."""
    import tomllib
    from pathlib import Path

    from flexstate.io.zoo import ZOO_DIR

    root = Path(__file__).resolve().parents[2]
    data = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    pkg = ZOO_DIR.relative_to(root / "models").as_posix().replace("/", ".")
    assert pkg == "flexstate.io.zoo" and set(data[pkg]) >= {"*.flexmodel", "*.md"}
