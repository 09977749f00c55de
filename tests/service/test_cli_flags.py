"""Presets carry the paper's settings; flags override them; bad values are refused clearly."""

import pytest

from flexstate.errors import ConfigError
from flexstate_service.cli import build_parser
from flexstate_service.commands._common import config_from_args


def _cfg(*argv):
    return config_from_args(build_parser().parse_args(["train", "DATA", "-o", "m", *argv]))


def test_presets_are_the_papers():
    d = _cfg()
    assert (d.stride, d.features.n_keypoints, d.n_shapemes, d.n_states, d.n_components) == (3, 128, 32, 13, 5)
    s = _cfg("--preset", "static")
    assert (s.stride, s.features.n_keypoints, s.n_shapemes, s.n_states, s.n_components) == (5, 250, 32, 11, 7)
    assert (s.features.n_r, s.features.n_theta, s.features.hysteresis) == (6, 10, False)


def test_flags_override_the_preset():
    c = _cfg("--preset", "static", "--stride", "2", "-M", "64", "-R", "9", "-Q", "3", "-K", "16",
             "--seed", "4", "--pseudo-count", "0", "--learned-prior")
    assert (c.stride, c.features.n_keypoints, c.features.min_edge_points) == (2, 64, 64)
    assert (c.n_states, c.n_components, c.n_shapemes, c.seed) == (9, 3, 16, 4)
    assert c.pseudo_count == 0 and c.learned_prior is True


@pytest.mark.parametrize("argv, flag", [(["--stride", "0"], "--stride 0: "), (["-Q", "40"], "--components/-Q 40: "),
                                        (["--pseudo-count", "-1"], "--pseudo-count -1.0: ")])
def test_bad_values_name_the_flag_as_typed(argv, flag):
    # The user typed a flag: the error names it, not the config field behind it.
    with pytest.raises(ConfigError) as err:
        _cfg(*argv)
    assert str(err.value).startswith(flag) and "=" not in str(err.value).split(":")[0]
