"""Datasets on disk: videos and image folders, strides, and errors naming the path."""

import cv2
import numpy as np
import pytest

from flexstate.errors import DatasetError
from flexstate.io.data import (
    MAX_VIDEO_FPS,
    MIN_VIDEO_FPS,
    VideoWriter,
    find_dataset,
    iter_frames,
    read_frames,
    source_fps,
    write_video,
)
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


# A full disk, for real: RLIMIT_FSIZE makes every write past the limit fail with EFBIG (SIGXFSZ
# ignored), as ENOSPC does on a full disk -- the OS refuses, not a stand-in of our code.
_LIMITED = """
import resource, signal, sys
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
limit = int(sys.argv[1])
resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
import numpy as np
from flexstate.io.data import write_video
from flexstate.errors import DatasetError
frames = np.random.default_rng(0).integers(0, 256, (int(sys.argv[3]), 64, 64), dtype=np.uint8)
try:
    write_video(sys.argv[2], frames, 30.0)
except DatasetError as exc:
    print("DatasetError", exc)
    sys.exit(3)
print("written")
"""


@pytest.mark.parametrize("n_frames", [200, 30])
def test_a_video_the_full_disk_cut_short_raises(tmp_path, n_frames):
    """OpenCV's writer says nothing when the disk fills (200 frames of 64x64 noise, 0.9 MB,
    cut at 200 kB: the file decodes to 64 frames and write_video returned as if whole); the
    writer's close checks the file and says so. 30 frames fit, and read back whole."""
    import subprocess
    import sys

    path = tmp_path / "v.avi"
    proc = subprocess.run([sys.executable, "-c", _LIMITED, "200000", str(path), str(n_frames)],
                          capture_output=True, text=True, timeout=120)
    if n_frames == 30:
        assert proc.returncode == 0 and proc.stdout.strip() == "written", proc.stdout + proc.stderr
        want = np.random.default_rng(0).integers(0, 256, (30, 64, 64), dtype=np.uint8)
        assert np.array_equal(read_frames(path), want)
        return
    assert proc.returncode == 3, proc.stdout + proc.stderr
    assert proc.stdout.startswith(f"DatasetError {path}: ") and "(a full disk?)" in proc.stdout, proc.stdout
    assert "Traceback" not in proc.stderr


def test_a_writer_closed_on_an_error_keeps_that_error(tmp_path):
    """The check is the close's; an error already on its way out of the ``with`` is the one
    raised (the file it leaves is short of nothing it was told, but is no video to judge)."""
    with pytest.raises(KeyError), VideoWriter(tmp_path / "v.avi", 30.0, (8, 8)) as w:
        w.write(np.zeros((8, 8), np.uint8))
        raise KeyError("mine")
    w.close()                          # closing again does nothing


def test_simulate_onto_a_full_disk_says_so_in_one_line(tmp_path):
    """``flexstate simulate`` writes through write_video: a full disk is an error naming the
    video (exit 2), not a dataset of short videos reported as written."""
    import subprocess
    import sys

    script = ("import resource, signal, sys\n"
              "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
              "resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, 100_000))\n"
              "from flexstate_service.cli import main\n"
              "sys.exit(main(sys.argv[1:]))\n")
    proc = subprocess.run([sys.executable, "-c", script, "simulate", "static", "-n", "1", "--frames", "60",
                           "-o", str(tmp_path / "out"), "--quiet"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stdout + proc.stderr[-2000:]
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("flexstate simulate: error: ") and last.endswith("(a full disk?)"), last
    assert "Traceback" not in proc.stderr
