"""Datasets on disk: videos and image folders, strides, and errors naming the path."""

import cv2
import numpy as np
import pytest

from flexstate.data import (
    MAX_VIDEO_FPS,
    MIN_VIDEO_FPS,
    VideoWriter,
    find_dataset,
    iter_frames,
    read_frames,
    source_fps,
    write_video,
)
from flexstate.errors import DatasetError
from synth import make_sequence


def test_video_and_image_folder_sequences(tmp_path):
    rng = np.random.default_rng(0)
    frames = make_sequence("tri_to_square", rng, 20)
    write_video(tmp_path / "a" / "v.avi", frames, fps=250)
    folder = tmp_path / "b" / "s1"
    folder.mkdir(parents=True)
    for i, f in enumerate(frames):            # colour PNGs: read back as grey
        cv2.imwrite(str(folder / f"{i:04d}.png"), cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
    ds = find_dataset(tmp_path)
    assert ds.actions == ("a", "b") and ds.labels() == ["a", "b"]
    assert np.array_equal(read_frames(ds.sequences[0].path), frames)   # FFV1 is lossless
    assert np.array_equal(read_frames(ds.sequences[1].path, stride=3), frames[::3])
    assert np.array_equal(read_frames(ds.sequences[0].path, stride=4), frames[::4])   # grabbed, not decoded
    assert source_fps(ds.sequences[0].path) == pytest.approx(250)
    assert source_fps(folder) is None


def test_errors_name_the_path(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        find_dataset(tmp_path / "nope")
    with pytest.raises(DatasetError, match="no action folders"):
        find_dataset(tmp_path)
    (tmp_path / "only").mkdir()
    with pytest.raises(DatasetError, match="only"):
        find_dataset(tmp_path)
    write_video(tmp_path / "only" / "v.avi", make_sequence("tri_to_square", np.random.default_rng(0), 5), 30.0)
    with pytest.raises(DatasetError, match="only one action"):
        find_dataset(tmp_path)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match=r"empty.*holds no sequence"):
        find_dataset(tmp_path)


def test_unreadable_and_zero_frame_videos(tmp_path):
    bad = tmp_path / "bad.avi"
    bad.write_bytes(b"this is not a video")
    with pytest.raises(DatasetError, match="bad.avi"):
        read_frames(bad)
    empty = tmp_path / "empty.avi"
    vw = cv2.VideoWriter(str(empty), cv2.VideoWriter_fourcc(*"FFV1"), 30, (32, 32), isColor=False)
    vw.release()
    with pytest.raises(DatasetError, match="empty.avi"):
        read_frames(empty)
    with pytest.raises(DatasetError, match="stride"):
        read_frames(bad, stride=0)
    with pytest.raises(DatasetError, match="no such"):
        list(iter_frames(tmp_path / "missing.avi"))


@pytest.mark.parametrize("fps", [1000.0, 1000.01, 1234.0, 2000.0, 0.0005, 1e-9])
def test_fast_and_slow_sources_keep_every_frame(tmp_path, fps):
    # OpenCV's AVI muxer drops frames above 1000 fps (30 of 50 kept at 1000.01 fps, unguarded).
    frames = np.stack([np.full((8, 8), i, np.uint8) for i in range(50)])
    path = write_video(tmp_path / "v.avi", frames, fps=fps)
    assert np.array_equal(read_frames(path), frames)
    assert source_fps(path) == pytest.approx(min(max(fps, MIN_VIDEO_FPS), MAX_VIDEO_FPS))


@pytest.mark.parametrize("fps", [0.0, -3.0, float("nan"), float("inf")])
def test_a_rate_that_is_no_rate_is_refused(tmp_path, fps):
    with pytest.raises(DatasetError, match="frame rate"):
        VideoWriter(tmp_path / "v.avi", fps, (8, 8))
