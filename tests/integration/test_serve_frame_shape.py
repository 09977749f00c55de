"""One frame-size rule in serve as in train and classify: a ``--frame-shape`` the model was
not trained on is refused at start (real daemon process), one line naming where it was set."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from flexstate_clients.zenoh_args import free_port
from synth import ELLIPSE_SHAPE


def _serve(model: Path, *args: str) -> tuple[int, list[str]]:
    cmd = [sys.executable, "-m", "flexstate_service.serve", "--model", str(model),
           "--listen", f"tcp/127.0.0.1:{free_port()}", *args]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=90)
    return out.returncode, out.stderr.splitlines()


def test_a_frame_shape_unlike_the_models_is_refused_at_start(tiny_model_path: Path, tmp_path: Path) -> None:
    h, w = ELLIPSE_SHAPE
    other = f"{2 * h}x{2 * w}"
    rc, lines = _serve(tiny_model_path, "--frame-shape", other)
    # Before: it served, and every frame was a rejection nobody was told about at start.
    assert rc == 2 and len(lines) == 1 and "Traceback" not in lines[0], lines
    assert lines[0].startswith(f"flexstate serve: error: --frame-shape {other}: the model ")
    assert f"trained on {h}x{w} (HxW) frames" in lines[0] and "drop --frame-shape" in lines[0]
    assert "warmed_up" not in "\n".join(lines)

    toml = tmp_path / "serve.toml"
    toml.write_text(f'frame_shape = "{other}"\n')
    rc, lines = _serve(tiny_model_path, "--config", str(toml))
    assert rc == 2 and len(lines) == 1, lines
    assert f"{toml}: frame_shape = '{other}'" in lines[0] and f"remove frame_shape from {toml}" in lines[0]


def test_frames_of_another_size_than_the_models_are_counted_rejections_with_the_reason(
        tiny_model_path: Path, tmp_path: Path) -> None:
    from synth import ellipse_sequence, write_video

    h, w = ELLIPSE_SHAPE
    video = write_video(tmp_path / "big.avi", ellipse_sequence("widen", 20, shape=(h + 8, w + 8)))
    rc, lines = _serve(tiny_model_path, "--source", f"file:{video}", "--pace", "max", "--exit-when-done",
                       "--preview-hz", "0")
    assert rc == 0, lines
    rejected = [line for line in lines if "event=frame_rejected" in line]
    assert rejected and all('kind=shape' in line and f'expected="[{h}, {w}]"' in line for line in rejected)
    stopped = next(line for line in lines if "event=stopped" in line)
    assert " received=20 " in stopped and " bad=20 " in stopped and " processed=0 " in stopped
