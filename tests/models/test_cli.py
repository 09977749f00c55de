"""The learning CLI end to end, as a user runs it: real processes, real video files."""

import json
import subprocess
import sys

import pytest

from synth import write_dataset

FLAGS = ["--method", "paper", "--stride", "2", "-M", "48", "-K", "12", "-R", "4", "-Q", "3"]


def flexstate(*args, check=True):
    proc = subprocess.run([sys.executable, "-m", "flexstate_service.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=240)
    if check and proc.returncode != 0:
        raise AssertionError(f"flexstate {args} failed ({proc.returncode}):\n{proc.stderr}")
    return proc


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("data"), n_per_action=4, n_frames=50)


@pytest.fixture(scope="module")
def model(dataset, tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "m.flexmodel"
    out = flexstate("train", dataset, "-o", path, *FLAGS, "--json")
    summary = json.loads(out.stdout)
    assert summary["counts"] == {"square_to_tri": 4, "tri_to_square": 4}
    assert summary["frames"] == 8 * 25 and summary["stride"] == 2
    return path


def test_classify_json(model, dataset):
    videos = sorted(dataset.glob("*/*.avi"))
    out = flexstate("classify", model, *videos, "--json")
    rows = [json.loads(line) for line in out.stdout.splitlines()]
    assert [r["path"] for r in rows] == [str(v) for v in videos]
    correct = 0
    for r, v in zip(rows, videos, strict=True):
        assert set(r["posterior"]) == {"square_to_tri", "tri_to_square"}
        assert sum(r["posterior"].values()) == pytest.approx(1.0)
        assert r["processed"] == 25 and r["stride"] == 2
        if r["decision_frame"] is not None:
            # frame numbers count source frames: even at stride 2, within 0..49
            assert r["decision_frame"] % 2 == 0 and 0 <= r["decision_frame"] < 50
        correct += r["action"] == v.parent.name
    assert correct >= 7


def test_classify_takes_folders_and_answers_each_file_as_alone(model, dataset, tmp_path):
    """A folder of videos and a dataset folder stand for their videos; each answer is the
    one the file gets alone (no shared random state across files); a bad file is reported
    and skipped, the others answered, exit 1."""
    videos = sorted(dataset.glob("*/*.avi"))
    alone = {str(v): json.loads(flexstate("classify", model, v, "--json").stdout) for v in videos[:3]}
    rows = [json.loads(line) for line in flexstate("classify", model, dataset, "--json").stdout.splitlines()]
    assert sorted(r["path"] for r in rows) == sorted(str(v) for v in videos)
    for r in rows:
        if r["path"] in alone:
            assert r == alone[r["path"]]
    folder = videos[0].parent
    rows = [json.loads(line) for line in flexstate("classify", model, folder, "--json").stdout.splitlines()]
    assert [r["path"] for r in rows] == [str(v) for v in sorted(folder.glob("*.avi"))]
    bad = tmp_path / "bad.avi"
    bad.write_bytes(b"not a video")
    p = flexstate("classify", model, videos[0], bad, "--json", check=False)
    assert p.returncode == 1 and "bad.avi" in p.stderr and "Traceback" not in p.stderr
    assert [json.loads(line)["path"] for line in p.stdout.splitlines()] == [str(videos[0])]


def test_classify_stride_override_changes_frame_count(model, dataset):
    video = sorted(dataset.glob("tri_to_square/*.avi"))[0]
    row = json.loads(flexstate("classify", model, video, "--json", "--stride", "5").stdout)
    assert row["processed"] == 10 and row["stride"] == 5


def test_info(model):
    out = flexstate("info", model)
    assert "square_to_tri, tri_to_square" in out.stdout and "R=4" in out.stdout
    header = json.loads(flexstate("info", model, "--json").stdout)
    assert header["config"]["n_states"] == 4 and header["meta"]["counts"]["tri_to_square"] == 4


def test_evaluate_writes_table_plots_and_json(dataset, tmp_path):
    out_dir = tmp_path / "ev"
    flexstate("evaluate", dataset, *FLAGS, "--repeats", "3", "--train-per-class", "2",
              "--grid", "R=3,4", "Q=2,3", "--out", out_dir)
    for name in ("results.md", "results.json", "rate_over_time.png", "state_distribution.png",
                 "pca_trajectories.png", "single_frame_probe.png"):
        assert (out_dir / name).stat().st_size > 0, name
    res = json.loads((out_dir / "results.json").read_text())
    assert res["repeats"] == 3 and len(res["grid"]) == 4
    g = res["grid"][0]
    assert {"recall", "balanced_accuracy", "bos_svm_balanced_accuracy",
            "last_frame_svm_balanced_accuracy", "dtw_1nn_balanced_accuracy", "rate_over_time"} <= set(g)
    assert 0.0 <= g["dtw_1nn_balanced_accuracy"] <= 1.0
    assert len(g["rate_over_time"]) == 25
    assert "| (3,2) |" in (out_dir / "results.md").read_text()
    assert len(res["single_frame_rate"]) == len(res["single_frame_positions"]) == 21
    assert "Single-frame probe" in (out_dir / "results.md").read_text()
    # results.json reads back into the same Evaluation: its table is the one in results.md.
    from flexstate.evaluation.evaluate import Evaluation, markdown_table

    assert markdown_table(Evaluation.from_dict(res)) in (out_dir / "results.md").read_text()
    assert (out_dir / "rate_over_time.png").read_bytes()[:4] == b"\x89PNG"


def test_bad_dataset_folders_give_one_clear_error(tmp_path, model):
    (tmp_path / "lonely").mkdir()
    (tmp_path / "lonely" / "x.avi").write_bytes(b"garbage")
    p = flexstate("train", tmp_path, "-o", tmp_path / "m.flexmodel", check=False)
    assert p.returncode == 2 and "only one action" in p.stderr and "Traceback" not in p.stderr
    p = flexstate("train", tmp_path / "absent", "-o", tmp_path / "m.flexmodel", check=False)
    assert p.returncode == 2 and "does not exist" in p.stderr
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "y.avi").write_bytes(b"garbage")
    p = flexstate("train", tmp_path, "-o", tmp_path / "m.flexmodel", check=False)
    assert p.returncode == 2 and "x.avi" in p.stderr and "Traceback" not in p.stderr
    bad_model = tmp_path / "bad.flexmodel"
    bad_model.write_bytes(b"nope")
    p = flexstate("classify", bad_model, tmp_path / "lonely" / "x.avi", check=False)
    assert p.returncode == 2 and "not a flexstate model" in p.stderr
    p = flexstate("evaluate", tmp_path, "--train-per-class", "6", check=False)
    assert p.returncode == 2 and "Traceback" not in p.stderr


def test_a_closed_pipe_ends_quietly():
    """`flexstate info MODEL | head -1`: the reader leaves early; no traceback, exit 141."""
    from flexstate.io.zoo import default_model_path

    proc = subprocess.Popen([sys.executable, "-m", "flexstate_service.cli", "info", str(default_model_path("dynamic"))],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()                    # before the child has written anything
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == 141, err
    assert "Traceback" not in err and "BrokenPipe" not in err, err
