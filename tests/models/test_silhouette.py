"""flexstate.methods.flex.silhouette against brute-force numpy, and on a square of known position."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from flexstate.methods.flex.silhouette import (
    N_PER_MASK,
    SIZE,
    SilhouetteTracker,
    mask_moments,
    reduce_frame,
    sequence_silhouettes,
)
from synth import texture


def _brute(mask):
    n = mask.shape[0]
    ys, xs = np.nonzero(mask)
    a = len(xs)
    cx, cy = xs.mean(), ys.mean()
    vx, vy = ((xs - cx) ** 2).mean(), ((ys - cy) ** 2).mean()
    cxy = ((xs - cx) * (ys - cy)).mean()
    l2, l1 = np.linalg.eigvalsh(np.array([[vx, cxy], [cxy, vy]]))
    tr = vx + vy
    return np.array([a / n / n, cx / n, cy / n, np.sqrt(vx) / n, np.sqrt(vy) / n,
                     np.log((l1 + 1e-3) / max(l2, 1e-3)), (vx - vy) / (tr + 1e-9), 2 * cxy / (tr + 1e-9)])


@pytest.mark.parametrize("seed", range(6))
def test_mask_moments_match_brute_force(seed):
    rng = np.random.default_rng(seed)
    mask = np.zeros((SIZE, SIZE), np.float32)
    if seed % 2:                                    # scattered pixels
        mask[rng.random((SIZE, SIZE)) < rng.uniform(0.02, 0.5)] = 1
    else:                                           # a random rotated ellipse
        yy, xx = np.mgrid[:SIZE, :SIZE]
        c, s = np.cos(th := rng.uniform(0, np.pi)), np.sin(th)
        u, v = (xx - rng.uniform(20, 44)) * c + (yy - rng.uniform(20, 44)) * s, -(xx - 32) * s + (yy - 32) * c
        mask[(u / rng.uniform(4, 15)) ** 2 + (v / rng.uniform(2, 8)) ** 2 <= 1] = 1
    np.testing.assert_allclose(mask_moments(mask), _brute(mask), rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("shape", [(256, 256), (512, 384), (480, 640), (100, 90)])
def test_reduce_frame_is_the_block_mean_within_one_grey_level(shape):
    rng = np.random.default_rng(sum(shape))
    frame = rng.integers(0, 256, shape, dtype=np.uint8)
    small = reduce_frame(frame)
    assert small.shape == (SIZE, SIZE) and small.dtype == np.uint8
    h, w = shape
    # halvings are exact box means and area weights are linear: OpenCV's one-call area means
    area = cv2.resize(frame, (SIZE, SIZE), interpolation=cv2.INTER_AREA).astype(np.int16)
    assert np.abs(small - area).max() <= 1
    if h % (2 * SIZE) or w % (2 * SIZE):      # no halving: exactly OpenCV's
        assert np.array_equal(small, area)
    if h % SIZE == 0 and w % SIZE == 0:        # plain numpy: the mean of each block
        want = frame.reshape(SIZE, h // SIZE, SIZE, w // SIZE).astype(np.float64).mean(axis=(1, 3))
        assert np.abs(small - want).max() <= 1.0


def test_empty_mask_gives_area_zero_and_the_centre():
    assert mask_moments(np.zeros((SIZE, SIZE), np.float32)).tolist() == [0, 0.5, 0.5, 0, 0, 0, 0, 0]


def _moving_square(value, bg_lo, bg_hi, n=40, side=8, seed=0):
    """A square moving along a diagonal-and-back path on a textured background; its true centre."""
    rng = np.random.default_rng(seed)
    bg = texture(rng, SIZE, bg_lo, bg_hi)
    frames, centres = [], []
    for t in range(n):
        x, y = 6 + int(round(1.2 * t)), 10 + int(round(25 + 20 * np.sin(t / 6)))
        f = bg.copy()
        f[y:y + side, x:x + side] = value
        frames.append(f)
        centres.append((x + (side - 1) / 2, y + (side - 1) / 2))
    return np.stack(frames), np.array(centres)


@pytest.mark.parametrize("polarity, value, lo, hi", [("bright", 220, 10, 80), ("dark", 15, 120, 220)])
def test_object_mask_centroid_follows_the_square(polarity, value, lo, hi):
    frames, centres = _moving_square(value, lo, hi)
    out = sequence_silhouettes(frames, polarity)
    obj = out[:, N_PER_MASK:]
    later = slice(8, None)        # once the square has left where it started
    np.testing.assert_allclose(obj[later, 1] * SIZE, centres[later, 0], atol=1.5)
    np.testing.assert_allclose(obj[later, 2] * SIZE, centres[later, 1], atol=1.5)
    np.testing.assert_allclose(obj[later, 0] * SIZE * SIZE, 64, atol=3)   # the square's area
    # the other polarity sees only the square's trail, not the square
    other = sequence_silhouettes(frames, "dark" if polarity == "bright" else "bright")[:, N_PER_MASK:]
    err = np.hypot(other[later, 1] * SIZE - centres[later, 0], other[later, 2] * SIZE - centres[later, 1])
    assert np.median(err) > 3


def test_first_frame_is_the_reference_and_reset_starts_anew():
    frames, _ = _moving_square(220, 10, 80)
    tr = SilhouetteTracker()
    first = tr.update(frames[:20])
    assert first[0, 0] == 0 and first[0, N_PER_MASK] == 0     # nothing differs from itself
    assert first[10, 0] > 0
    cont = tr.update(frames[20:25])          # no reset: frames 20.. against frame 0
    tr.reset()
    again = tr.update(frames[20:25])         # reset: frame 20 is the new reference
    assert again[0, 0] == 0 and again[0, N_PER_MASK] == 0 and cont[0, 0] > 0
    np.testing.assert_array_equal(again, SilhouetteTracker().update(frames[20:25]))
    np.testing.assert_array_equal(first, sequence_silhouettes(frames[:20]))


def test_batches_do_not_change_the_numbers():
    frames, _ = _moving_square(220, 10, 80)
    tr = SilhouetteTracker()
    parts = np.concatenate([tr.update(frames[i:i + 7]) for i in range(0, len(frames), 7)])
    np.testing.assert_array_equal(parts, sequence_silhouettes(frames))


def test_bad_polarity_is_refused():
    with pytest.raises(ValueError, match="polarity"):
        SilhouetteTracker(polarity="grey")
