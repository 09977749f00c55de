"""Edges, key points and shape contexts: invariances, exact counts, batching."""

import cv2
import numpy as np
import pytest

from flexstate.config import FeatureConfig
from flexstate.methods.paper.features import (
    edge_map,
    frame_features,
    key_point_indices,
    radial_edges,
    shape_contexts,
)

CFG = FeatureConfig(n_keypoints=64, min_edge_points=64)


def _brute_force(points, cfg):
    """Straight from the definition, one point pair at a time."""
    M = len(points)
    d = [np.hypot(*(points[j] - points[i])) for i in range(M) for j in range(M) if i != j]
    mean = np.mean(d)
    edges = radial_edges(cfg)
    out = np.zeros((M, cfg.n_bins))
    for i in range(M):
        for j in range(M):
            if i == j:
                continue
            v = points[j] - points[i]
            r = np.hypot(*v) / mean
            rb = int(np.sum(r >= edges))
            if rb >= cfg.n_r:
                continue
            tb = min(int((np.arctan2(v[1], v[0]) + np.pi) / (2 * np.pi) * cfg.n_theta), cfg.n_theta - 1)
            out[i, rb * cfg.n_theta + tb] += 1
    return out


def test_matches_brute_force_and_counts_points_inside_outer_ring():
    rng = np.random.default_rng(0)
    pts = rng.random((40, 2)).astype(np.float32) * 100
    sc = shape_contexts(pts, CFG)
    assert np.array_equal(sc, _brute_force(pts.astype(np.float64), CFG))
    d = np.linalg.norm(pts[None] - pts[:, None], axis=2)
    r = d / (d.sum() / (40 * 39))
    inside = ((r < CFG.r_outer) & ~np.eye(40, dtype=bool)).sum(axis=1)
    assert np.array_equal(sc.sum(axis=1), inside)
    assert (inside < 39).any(), "the test needs some points beyond the outer ring"


def test_invariant_to_translation_and_uniform_scaling():
    rng = np.random.default_rng(1)
    pts = rng.integers(0, 200, size=(3, 64, 2)).astype(np.float32)
    base = shape_contexts(pts, CFG)
    assert np.array_equal(shape_contexts(pts + np.float32(37.0), CFG), base)
    assert np.array_equal(shape_contexts(pts * np.float32(4.0), CFG), base)
    # A non-power-of-two scale may move a pair sitting exactly on a bin edge; nearly all agree.
    assert (shape_contexts(pts * np.float32(3.3), CFG) == base).mean() > 0.999


def test_batched_equals_one_by_one():
    rng = np.random.default_rng(2)
    pts = rng.random((5, 64, 2)).astype(np.float32) * 255
    batched = shape_contexts(pts, CFG)
    for b in range(5):
        assert np.array_equal(batched[b], shape_contexts(pts[b], CFG))


def test_key_points_evenly_spaced_from_start():
    idx = key_point_indices(100, 4, start=90)
    assert idx.tolist() == [90, 15, 40, 65]
    assert len(set(key_point_indices(1000, 128, 7))) == 128


def _disc_frame(size=128):
    img = np.full((size, size), 20, np.uint8)
    cv2.circle(img, (64, 64), 40, 220, -1)
    cv2.rectangle(img, (10, 10), (40, 30), 120, -1)
    return img


def test_canny_without_hysteresis_is_a_single_threshold():
    img = _disc_frame()
    single = edge_map(img, FeatureConfig(canny_low=10, canny_high=60, hysteresis=False))
    full_equal = edge_map(img, FeatureConfig(canny_low=60, canny_high=60, hysteresis=True))
    full_low = edge_map(img, FeatureConfig(canny_low=10, canny_high=60, hysteresis=True))
    assert np.array_equal(single, full_equal)               # low is ignored without hysteresis
    assert (full_low >= single).all() and full_low.sum() >= single.sum()


def test_frames_with_too_few_edges_are_missing():
    frames = np.stack([_disc_frame(), np.zeros((128, 128), np.uint8), np.full((128, 128), 255, np.uint8)])
    desc, missing = frame_features(frames, CFG, np.random.default_rng(0))
    assert missing.tolist() == [False, True, True]
    assert desc.shape == (3, 64, CFG.n_bins)
    assert np.all(desc[1:] == 0)
    # Normalised by M-1: each descriptor sums to the fraction of other points inside the outer ring.
    assert 0.5 < desc[0].sum(axis=1).mean() <= 1.0


def test_same_seed_same_features():
    frames = np.stack([_disc_frame()] * 3)
    a, _ = frame_features(frames, CFG, np.random.default_rng(5))
    b, _ = frame_features(frames, CFG, np.random.default_rng(5))
    assert np.array_equal(a, b)


@pytest.mark.parametrize("bad", [dict(n_r=0), dict(r_inner=3.0), dict(blur_ksize=4), dict(n_keypoints=1)])
def test_bad_feature_config_is_refused(bad):
    from flexstate.errors import ConfigError

    with pytest.raises(ConfigError, match=next(iter(bad))):
        FeatureConfig(**bad)
