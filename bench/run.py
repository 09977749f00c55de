"""flexstate's benchmark suite: one command, every number side by side with its alternative.

    python bench/run.py [--quick] [--out FILE] [--only features,gmm,...]

Writes bench/results/<today, UTC>/run-<sections>.json unless --out says otherwise
(bench/results/README.md: one folder per date, and the index of what each file measured).

Sections (``--only`` takes a comma-separated subset):

- ``features``: ``PaperModel.frame_log_emissions`` (edges -> key points -> shape contexts ->
  shapeme histogram -> PCA -> emission log-likelihoods), batched, at 256x256 and 512x512,
  against the plain per-frame numpy version (``bench/plain.py``), plus a per-stage profile.
- ``gmm``: the emission log-likelihoods of one frame vs scikit-learn's
  ``GaussianMixture.predict_proba`` per frame (and both batched).
- ``filter``: one ``ForwardFilter.step`` for all actions (with the read-out).
- ``score``: the filter stepped over 43- and 1000-frame sequences (``ForwardFilter.trace``,
  emissions given) vs hmmlearn's ``GaussianHMM.score`` on the same model (one hmmlearn HMM
  per action); the log-likelihoods must agree.
- ``flex``: flexstate's own method stage by stage (the shipped ``dynamic`` model): the
  silhouette numbers of a frame and one read-out step, beside the paper's features and
  filter step on the same simulator frames.
- ``train``: ``flexstate train`` end to end from videos at the paper's size (12 sequences x
  128 processed frames x 128 key points, about 200k shape contexts).
- ``record``: the recorder per frame beside the FFV1 writer alone, and ``flexstate record``
  beside the daemon at 1000 Hz (every frame written? CPU of each).
- ``daemon``: ``flexstate serve`` fed at 1000 Hz over Zenoh by ``flexstate replay``, 60 s,
  without and with decimation (sleeping between frames), and without decimation with
  ``--busy-poll``: drops, latency and its histogram, CPU per process, resident set.

Everything runs on one core: BLAS/OpenMP threads are set to 1 before numpy is imported and
``cv2.setNumThreads(1)`` (training is timed as the CLI runs, with its default threads). The
alternatives are measured in the same run, round-robin, so their ratios hold on a busy
machine; wall-clock times are per frame (per call for the filter step), and each row also
reports the CPU time per frame of this thread, which other processes on the machine do not
inflate. Prints a table and writes JSON (machine, versions, every row).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

cv2.setNumThreads(1)
sys.path.insert(0, str(Path(__file__).resolve().parent))

from frames import ACTIONS, cloth_frames, cloth_sequence, write_dataset  # noqa: E402
from plain import plain_frame_log_emission  # noqa: E402
from procstat import cpu_s, rss_mb  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


# -- timing ------------------------------------------------------------------------------------
def compare(fns: dict[str, Callable[[], object]], rounds: int, items: int = 1,
            warmup: int = 1) -> dict[str, dict]:
    """Call every function once per round, round-robin; per-item wall and thread-CPU stats."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    wall = {k: [] for k in fns}
    cpu = {k: [] for k in fns}
    for _ in range(rounds):
        for k, fn in fns.items():
            c0, t0 = time.thread_time(), time.perf_counter()
            fn()
            t1, c1 = time.perf_counter(), time.thread_time()
            wall[k].append((t1 - t0) / items)
            cpu[k].append((c1 - c0) / items)
    return {k: _stats(wall[k], cpu[k]) for k in fns}


def _stats(wall: list[float], cpu: list[float]) -> dict:
    w = np.asarray(wall)
    med = float(np.median(w))
    return {"median_us": med * 1e6, "p99_us": float(np.percentile(w, 99)) * 1e6,
            "min_us": float(w.min()) * 1e6, "per_s": 1.0 / med if med > 0 else float("inf"),
            "cpu_median_us": float(np.median(cpu)) * 1e6, "n": len(w)}


class Report:
    def __init__(self) -> None:
        self.rows: list[dict] = []
        self.notes: dict[str, object] = {}
        self.backend: str | None = None

    def add(self, section: str, name: str, stats: dict, unit: str, *,
            vs: dict[str, dict] | None = None, target: str | None = None, **extra) -> dict:
        if self.backend is not None and not name.startswith("  "):
            name = f"{name} [{self.backend}]"
        row = {"section": section, "name": name, "unit": unit, "backend": self.backend,
               **stats, **extra}
        if vs:
            row["ratio"] = {k: v["median_us"] / stats["median_us"] for k, v in vs.items()}
        if target:
            row["target"] = target
        self.rows.append(row)
        return row

    def table(self) -> str:
        """One line a row; daemon rows: median/p99 = capture->belief latency, cpu = daemon CPU
        per processed frame, then drops and CPU cores of each process."""
        head = f"{'benchmark':<58} {'median':>10} {'p99':>10} {'cpu/item':>10} {'items/s':>10}  ratio (alternative / this)"
        lines = [head, "-" * len(head)]
        for r in self.rows:
            ratio = ", ".join(f"{v:.1f}x vs {k}" for k, v in r.get("ratio", {}).items())
            tgt = f"  [target {r['target']}]" if "target" in r else ""
            if "recorded" in r:
                ratio = (f"in the files {r['recorded']}/{r['sent']}, seq gaps {r['seq_gaps']}, daemon "
                         f"dropped {r['dropped']}; CPU cores: recorder {r['recorder_cpu_cores']:.2f}, "
                         f"daemon {r['daemon_cpu_cores']:.2f}")
            if r["section"] == "daemon":
                ratio = (f"dropped {r['dropped']}, rejected {r['rejected']}; CPU cores: daemon "
                         f"{r['daemon_cpu_cores']:.2f}, replay {r['replay_cpu_cores']:.2f}; RSS "
                         f"{r['daemon_rss_mb_start']:.0f} -> {r['daemon_rss_mb_end']:.0f} MB")
            lines.append(f"{r['section'] + ': ' + r['name']:<58} {_fmt(r['median_us']):>10} "
                         f"{_fmt(r['p99_us']):>10} {_fmt(r['cpu_median_us']):>10} "
                         f"{r['per_s']:>10.0f}  {ratio}{tgt}")
        return "\n".join(lines)


def _fmt(us: float) -> str:
    if us >= 1e6:
        return f"{us / 1e6:.2f} s"
    if us >= 1e3:
        return f"{us / 1e3:.2f} ms"
    return f"{us:.1f} us"


# -- machine -----------------------------------------------------------------------------------
def machine_info() -> dict:
    info: dict[str, object] = {"python": platform.python_version(), "numpy": np.__version__,
                               "opencv": cv2.__version__, "platform": platform.platform()}
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
        fields = dict(line.split(":", 1) for line in out.splitlines() if ":" in line)
        info["cpu"] = fields.get("Model name", "?").strip()
        info["cores"] = int(fields.get("CPU(s)", "0").strip() or 0)
        info["l2_cache"] = fields.get("L2 cache", "?").strip()
    except (OSError, subprocess.CalledProcessError):
        info["cpu"] = platform.processor() or "?"
        info["cores"] = os.cpu_count()
    for mod in ("sklearn", "hmmlearn", "numba", "scipy"):
        try:
            info[mod] = __import__(mod).__version__
        except ImportError:
            info[mod] = None
    try:
        from threadpoolctl import threadpool_info

        info["blas"] = [{k: p.get(k) for k in ("internal_api", "version", "architecture", "num_threads")}
                        for p in threadpool_info()]
    except ImportError:
        pass
    info["backend_default"] = _backend()
    info["backends_measured"] = backends()
    info["load_average_start"] = list(os.getloadavg())
    return info


def _backend() -> str:
    from flexstate import accel

    return accel.backend()


def backends() -> list[str]:
    """numpy always; numba too when it is installed (the optional ``fast`` extra)."""
    from flexstate import accel

    return ["numpy", "numba"] if accel.numba_available() else ["numpy"]


# -- the model the benchmarks run ---------------------------------------------------------------
def bench_model(quick: bool):
    """A PaperModel of the benchmark's size (M=128, 6x10 bins, K=32, R=13, Q=5, two actions),
    trained on cloth-like sequences."""
    from flexstate.config import preset
    from flexstate.methods.paper.classify import fit_model

    n_seq, n_frames = (3, 40) if quick else (6, 96)
    seqs, labels = [], []
    for ai, action in enumerate(ACTIONS):
        for i in range(n_seq):
            seqs.append(cloth_sequence(action, n_frames, 256, seed=100 * ai + i))
            labels.append(action)
    return fit_model(seqs, labels, preset("dynamic"))


# -- sections -----------------------------------------------------------------------------------
def bench_features(rep: Report, model, quick: bool) -> None:
    from flexstate.methods.paper.features import edge_map

    batch = 64
    rounds = 3 if quick else 8
    sources = [(f"{s}x{s}", s, n) for s, n in ((256, 128 if quick else 256), (512, 32 if quick else 64))]
    sim = _sim_frames(64 if quick else 128)
    if sim is not None:
        sources.append(("256x256 flexstate.sim", 256, len(sim)))
    for label, size, n in sources:
        frames = sim if "sim" in label else cloth_frames(n, size, seed=7)
        n_edges = [int(np.count_nonzero(edge_map(f, model.config.features))) for f in frames[:32]]
        batches = [frames[i:i + batch] for i in range(0, n, batch)]
        n_plain = min(n, 32)

        # An episode's evidence: frame_log_emissions without the check at the door, which
        # refuses frames of another size than the model's (the 512x512 rows). Seed 0: the
        # key points drawn from default_rng(0), as the plain version draws them.
        def ours(batches=batches):
            ep = model.new_episode(seed=0)
            for b in batches:
                ep.evidence(b)

        def plain(frames=frames[:n_plain]):
            rng = np.random.default_rng(0)
            for f in frames:
                plain_frame_log_emission(f, model, rng)

        small = [frames[i:i + 8] for i in range(0, n, 8)]     # the daemon's default batch

        def ours8(small=small):
            ep = model.new_episode(seed=0)
            for b in small:
                ep.evidence(b)

        def ours1(frames=frames):                              # the daemon keeping up at 1 kHz
            ep = model.new_episode(seed=0)
            for i in range(len(frames)):
                ep.evidence(frames[i:i + 1])

        fns = {"ours": ours, "plain": plain}
        if label == "256x256":
            fns["ours8"] = ours8
            fns["ours1"] = ours1
        res = compare(fns, rounds=rounds, items=1)
        for k, items in (("ours", n), ("plain", n_plain), ("ours8", n), ("ours1", n)):
            if k not in res:
                continue
            for key in ("median_us", "p99_us", "min_us", "cpu_median_us"):
                res[k][key] /= items
            res[k]["per_s"] = 1e6 / res[k]["median_us"]
        # Same seed, same numbers: the batched fast path against the plain one, frame by frame.
        le, miss = model.new_episode(seed=0).evidence(frames[:n_plain])
        rng = np.random.default_rng(0)
        diffs = []
        for b in range(n_plain):
            p = plain_frame_log_emission(frames[b], model, rng)
            if p is None:
                assert miss[b]
            else:
                diffs.append(float(np.max(np.abs(le[b] - p))))
        rep.add("features", f"frame_log_emissions {label} B={batch}", res["ours"],
                "frame", vs={"plain per-frame numpy": res["plain"]},
                target=">= 2000 frames/s" if label == "256x256" else None,
                edge_pixels_mean=float(np.mean(n_edges)),
                max_abs_diff_vs_plain=max(diffs) if diffs else None)
        rep.add("features", f"  plain per-frame numpy {label}", res["plain"], "frame")
        for k, b in (("ours8", 8), ("ours1", 1)):
            if k in res:
                rep.add("features", f"frame_log_emissions {label} B={b}", res[k], "frame",
                        vs={"plain per-frame numpy": res["plain"]})
        if "sim" not in label:
            _stage_profile(rep, model, frames, size, batch, rounds)


_SIM_CACHE: dict[int, np.ndarray | None] = {}


def _sim_frames(n: int) -> np.ndarray | None:
    """Frames of the cloth simulator (``flexstate.sim``), when it is there: a success and a
    failure sequence of n/2 frames each. None without it."""
    if n in _SIM_CACHE:
        return _SIM_CACHE[n]
    try:
        from flexstate.sim.dynamic import DynamicParams, simulate_sequence
    except ImportError:
        _SIM_CACHE[n] = None
        return None
    seqs = []
    for k in range(2):
        p = DynamicParams.sample(np.random.default_rng([5, k]))
        frames, _ = simulate_sequence(p, np.random.default_rng([6, k]), n // 2)
        seqs.append(frames)
    _SIM_CACHE[n] = np.concatenate(seqs)
    return _SIM_CACHE[n]


def _stage_profile(rep: Report, model, frames: np.ndarray, size: int, batch: int,
                   rounds: int) -> None:
    """Where the time goes, stage by stage, on the same frames."""
    from flexstate.methods.paper.features import (
        edge_map,
        frame_edge_indices,
        frame_features,
        shape_contexts,
    )
    from flexstate.methods.paper.shapemes import shapeme_histograms

    cfg = model.config.features
    frames = frames[:batch]
    kp = _key_points(frames, cfg)
    nb = len(frames)
    desc, _ = frame_features(frames, cfg, np.random.default_rng(0))
    sh = shapeme_histograms(desc, model.shapemes)
    stages = {
        "edges (blur+Canny), OpenCV": lambda: [edge_map(f, cfg) for f in frames],
        "edge list (frame_edge_indices)": lambda: [frame_edge_indices(f, cfg) for f in frames],
        "frame_features (edges..SC)": lambda: frame_features(frames, cfg, np.random.default_rng(0)),
        f"shape_contexts (B={len(kp)})": lambda: _sc(kp, cfg),
        "shapeme_histograms": lambda: shapeme_histograms(desc, model.shapemes),
        "log_emissions (PCA+GMM)": lambda: model.log_emissions_from_sh(sh),
        "plain shape context, per frame": lambda: [shape_contexts(p, cfg) for p in kp],
    }
    st = compare(stages, rounds=rounds, items=nb)
    for k, v in st.items():
        if "shape" in k and "histograms" not in k:     # per key-point set, not per frame
            v = _rescale(v, nb / len(kp))
        rep.add("features", f"  stage {size}: {k}", v, "frame")


def _rescale(st: dict, factor: float) -> dict:
    out = dict(st)
    for key in ("median_us", "p99_us", "min_us", "cpu_median_us"):
        out[key] = st[key] * factor
    out["per_s"] = 1e6 / out["median_us"]
    return out


def _sc(kp, cfg):
    from flexstate.methods.paper import features

    fast = getattr(features, "shape_contexts_fast", None)
    return fast(kp, cfg) if fast is not None else features.shape_contexts(kp, cfg)


def _key_points(frames, cfg):
    from flexstate.methods.paper.features import frame_key_points

    rng = np.random.default_rng(0)
    out = []
    for f in frames:
        p = frame_key_points(f, cfg, rng)
        if p is not None:
            out.append(p)
    return np.stack(out)


def bench_gmm(rep: Report, model, quick: bool) -> None:
    from scipy.special import softmax
    from sklearn.decomposition import PCA
    from sklearn.mixture import GaussianMixture

    ss = model.state_space
    gmm = GaussianMixture(n_components=ss.n_states, covariance_type="full")
    gmm.weights_, gmm.means_, gmm.covariances_ = ss.weights_, ss.means_, ss.covariances_
    gmm.precisions_cholesky_ = np.linalg.inv(np.linalg.cholesky(ss.covariances_)).transpose(0, 2, 1)
    pca = PCA(n_components=ss.n_components)
    pca.mean_, pca.components_ = ss.pca_mean_, ss.pca_components_
    pca.n_features_in_ = len(ss.pca_mean_)
    frames = cloth_frames(256, 256, seed=11)
    sh, missing = model.shapeme_histograms(frames, np.random.default_rng(0))
    sh = sh[~missing]
    n = 64 if quick else 256
    sh = np.resize(sh, (n, sh.shape[1]))
    ours_post = softmax(model.log_emissions_from_sh(sh), axis=1)
    sk_post = gmm.predict_proba(pca.transform(sh))
    agree = float(np.max(np.abs(ours_post - sk_post)))

    def ours_one():
        for i in range(n):
            model.log_emissions_from_sh(sh[i:i + 1])

    def sk_one():
        for i in range(n):
            gmm.predict_proba(pca.transform(sh[i:i + 1]))

    res = compare({"ours": ours_one, "sklearn": sk_one}, rounds=5 if quick else 15, items=n)
    rep.add("gmm", "log emissions, one frame per call", res["ours"], "frame",
            vs={"sklearn predict_proba per frame": res["sklearn"]}, max_abs_diff_posterior=agree)
    rep.add("gmm", "  sklearn PCA.transform+predict_proba per frame", res["sklearn"], "frame")
    res = compare({"ours": lambda: model.log_emissions_from_sh(sh),
                   "sklearn": lambda: gmm.predict_proba(pca.transform(sh))},
                  rounds=10 if quick else 40, items=n)
    rep.add("gmm", f"log emissions, batch of {n}", res["ours"], "frame",
            vs={"sklearn predict_proba batched": res["sklearn"]})


def bench_filter(rep: Report, model, quick: bool) -> None:
    T = 1000
    _, X = model.sample(ACTIONS[0], T, np.random.default_rng(3))
    le = model.state_space.log_emission_pca(X)
    f = model.new_filter()
    n_rep = 3 if quick else 20
    wall, cpu = [], []
    for _ in range(n_rep):
        f.reset()
        for t in range(T):
            c0, t0 = time.thread_time(), time.perf_counter()
            f.step(le[t])
            t1, c1 = time.perf_counter(), time.thread_time()
            wall.append(t1 - t0)
            cpu.append(c1 - c0)
    rep.add("filter", "ForwardFilter.step (2 actions, R=13, read-out)", _stats(wall, cpu), "step",
            target="<= 20 us")


def bench_score(rep: Report, model, quick: bool) -> None:
    """Whole sequences: the filter stepped over them (``ForwardFilter.trace``) beside
    hmmlearn's ``score`` on the same model; the log-likelihoods must agree. (The fast
    whole-sequence ``score`` had no caller outside tests and this suite: removed.)"""
    from hmmlearn.hmm import GaussianHMM

    ss = model.state_space
    hmms = []
    for a in range(len(model.actions)):
        h = GaussianHMM(n_components=ss.n_states, covariance_type="full", init_params="", params="")
        h.startprob_, h.transmat_ = model.startprob[a], model.transmat[a]
        h.means_, h.covars_ = ss.means_, ss.covariances_
        hmms.append(h)
    f = model.new_filter()
    for T in (43, 1000):
        _, X = model.sample(ACTIONS[1], T, np.random.default_rng(T))
        # hmmlearn's GaussianHMM has no mixture weights in its emissions: compare the same model.
        le = ss.log_emission_pca(X, include_weights=False)
        ref = np.array([h.score(X) for h in hmms])
        ours = f.trace(le)[-1]
        rel = float(np.max(np.abs(ours - ref) / np.abs(ref)))
        assert rel < 1e-9, f"the forward filter disagrees with hmmlearn: {ours} vs {ref}"
        rounds = (5 if quick else 30) if T > 100 else (20 if quick else 200)
        res = compare({
            "ours": lambda le=le: f.trace(le),
            "hmmlearn": lambda X=X: [h.score(X) for h in hmms],
        }, rounds=rounds, items=1)
        rep.add("score", f"ForwardFilter.trace, T={T}, emissions given", res["ours"], "sequence",
                vs={"hmmlearn GaussianHMM.score x2": res["hmmlearn"]},
                max_rel_diff_vs_hmmlearn=rel)
        rep.add("score", f"  hmmlearn score x{len(hmms)}, T={T}", res["hmmlearn"], "sequence")


def bench_flex(rep: Report, model, quick: bool) -> None:
    """flexstate's own method stage by stage (the shipped ``dynamic`` model), beside the
    paper's stages on the same simulator frames, round-robin in one run: the silhouette
    numbers of a frame (``flexstate.methods.flex.silhouette``, through the episode's ``evidence``) beside
    the paper's features -> log emissions; one read-out step with the stopping rule
    (``FlexEpisode.step``, every call on the model's clock) beside the paper's filter step
    with its decision rule (``PaperEpisode.step``)."""
    from flexstate.io.persist import load_model
    from flexstate.io.zoo import default_model_path

    flex = load_model(default_model_path("dynamic"))
    assert flex.method == "flex", flex.method
    frames = _sim_frames(64 if quick else 256)
    if frames is None:
        return
    T = len(frames)
    rounds = 3 if quick else 10

    def flex_evidence():                      # one frame a call, as the daemon feeds it
        ep = flex.new_episode()
        for t in range(T):
            ep.evidence(frames[t:t + 1])

    def paper_evidence(batch):
        ep = model.new_episode()
        for t in range(0, T, batch):
            ep.evidence(frames[t:t + batch])

    res = compare({"flex": flex_evidence, "paper1": lambda: paper_evidence(1),
                   "paper8": lambda: paper_evidence(8)}, rounds=rounds, items=T)
    rep.add("flex", "silhouette numbers, 256x256, one frame a call", res["flex"], "frame",
            vs={"paper features, one frame a call": res["paper1"]}, target="<= 50 us")
    rep.add("flex", "  paper: features -> log emissions, B=1", res["paper1"], "frame")
    rep.add("flex", "  paper: features -> log emissions, B=8", res["paper8"], "frame")

    ev, _ = flex.new_episode().evidence(frames)
    le, missing = model.new_episode().evidence(frames)

    def flex_steps():
        ep = flex.new_episode()
        for t in range(T):
            ep.step(ev[t], t * flex.stride)

    def paper_steps():
        ep = model.new_episode()
        for t in range(T):
            ep.step(None if missing[t] else le[t], t * model.stride)

    res = compare({"flex": flex_steps, "paper": paper_steps}, rounds=rounds, items=T)
    rep.add("flex", "read-out step + stopping rule (FlexEpisode.step)", res["flex"], "step",
            vs={"paper filter step + decision rule": res["paper"]}, target="<= 20 us")
    rep.add("flex", "  paper: filter step + decision rule (PaperEpisode.step)", res["paper"], "step")

    # The scene check (flexstate.methods.flex.scene): once an episode, on its first frame's 64x64 reduction
    # (the tracker's reference), against 48 known scenes: what that first frame pays on top.
    from flexstate.methods.flex.scene import SceneModel, scene_features
    from flexstate.methods.flex.silhouette import reduce_frame

    small = reduce_frame(frames[0])
    known = SceneModel().fit(scene_features(small) + np.random.default_rng(0).normal(0, 0.01, (48, 10)))

    def scene_check():
        for _ in range(T):
            known.is_novel(scene_features(small))

    res = compare({"scene": scene_check}, rounds=rounds, items=T)
    rep.add("flex", "scene check (features + novelty vs 48 scenes), once an episode", res["scene"], "episode",
            target="<= 50 us")


def bench_train(rep: Report, quick: bool, backend: str | None = None) -> None:
    n_seq, n_proc = (2, 48) if quick else (6, 128)
    stride = 3
    with tempfile.TemporaryDirectory(prefix="flexstate-bench-") as tmp:
        data = write_dataset(Path(tmp) / "data", n_seq, n_proc * stride, 256, seed=500)
        cmd = [str(Path(sys.executable).with_name("flexstate")), "train", str(data),
               "-o", str(Path(tmp) / "m.flexmodel"), "--json"]
        if not Path(cmd[0]).exists():
            cmd = [sys.executable, "-m", "flexstate_service.cli", *cmd[1:]]
        # As a user runs it: default threads; the backend under test.
        env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
        if backend is not None:
            env["FLEXSTATE_BACKEND"] = backend
        t0, c0 = time.perf_counter(), os.times()
        out = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
        wall, c1 = time.perf_counter() - t0, os.times()
        if out.returncode != 0:
            raise RuntimeError(f"flexstate train failed: {out.stderr.strip()}")
        summary = json.loads(out.stdout.strip().splitlines()[-1])
    cpu = (c1.children_user - c0.children_user) + (c1.children_system - c0.children_system)
    st = {"median_us": wall * 1e6, "p99_us": wall * 1e6, "min_us": wall * 1e6,
          "per_s": summary.get("frames", 2 * n_seq * n_proc) / wall, "cpu_median_us": cpu * 1e6, "n": 1}
    # The summary's fields are the served method's (shape contexts: the paper's only).
    rep.add("train", f"flexstate train, {2 * n_seq} videos x {n_proc} frames (end to end)", st,
            "run", target="<= 20 s" if not quick else None, method=summary.get("method"),
            shape_contexts=summary.get("shape_contexts"), train_accuracy=summary.get("train_accuracy"),
            internal_seconds=summary.get("seconds"))


def _serve(model_path: Path, endpoint: str, prefix: str, stride: int, busy_poll: bool,
           log_path: Path) -> Any:
    """``flexstate serve`` on ``endpoint``, returned once its status answers."""
    from flexstate_clients import wire
    from flexstate_clients._daemon_proc import DaemonProcess

    daemon = DaemonProcess(["--model", str(model_path), "--listen", endpoint, "--prefix", prefix,
                            "--cam", "cam0", "--stride", str(stride), "--log-level", "warning",
                            *(["--busy-poll"] if busy_poll else [])], log_path)
    daemon.wait_ready_with(["-e", endpoint], wire.Keys(prefix, "cam0"), 60.0)
    return daemon


def _stop(proc: Any) -> None:
    """SIGTERM (the daemon's and the recorder's clean stop), then kill after 15 s."""
    from flexstate_clients._daemon_proc import stop_process

    stop_process(getattr(proc, "proc", proc), timeout=15)


def bench_daemon(rep: Report, quick: bool, model, seconds: float | None = None,
                 runs: tuple[tuple[int, bool], ...] = ((1, False), (3, False), (1, True))) -> None:
    """The daemon end to end: ``flexstate serve`` fed at 1000 Hz over Zenoh by the replay
    client (``flexstate replay``), both subprocesses on this machine, loopback TCP.

    Runs, each (stride, busy poll): by default no decimation (every frame processed) and
    decimation 3 with the daemon's default idle sleep, and no decimation with ``--busy-poll``
    (the setting for every frame at 1 kHz). Reported per run:
    ring drops and rejections, capture -> belief latency (p50/p99/max, from the replay
    client's report: received by the client, and published by the daemon), the achieved
    rate, CPU use of each process (from /proc and rusage), and the daemon's resident set at
    the start and end and every second (growth would mean a leak per episode), and the replay
    client's latency histogram.
    """
    import resource
    import uuid

    from flexstate.io.persist import save_model
    from flexstate_clients.zenoh_args import free_port

    seconds = int(seconds or (10 if quick else 60))
    n_frames = 500                          # per sequence; two sequences = 1 s at 1000 Hz

    with tempfile.TemporaryDirectory(prefix="flexstate-bench-daemon-") as tmp:
        tmp_path = Path(tmp)
        model_path = tmp_path / "bench.flexmodel"
        save_model(model, model_path)
        data = write_dataset(tmp_path / "data", 1, n_frames, 256, seed=900)
        for stride, busy_poll in runs:
            endpoint = f"tcp/127.0.0.1:{free_port()}"
            prefix = f"bench{uuid.uuid4().hex[:6]}"
            daemon = _serve(model_path, endpoint, prefix, stride, busy_poll,
                            tmp_path / f"daemon-{stride}-{int(busy_poll)}.log")
            tag = f"{stride}{'-busy' if busy_poll else ''}"
            report_path = tmp_path / f"report-{tag}.json"
            replay_out = open(tmp_path / f"replay-{tag}.log", "w")
            try:
                rss0, cpu0, t0 = rss_mb(daemon.pid), cpu_s(daemon.pid), time.perf_counter()
                ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
                replay = subprocess.Popen(
                    [sys.executable, "-m", "flexstate_service.cli", "replay", str(data),
                     "-e", endpoint, "--prefix", prefix, "--cam", "cam0", "--rate", "1000",
                     "--loop", str(seconds), "--report", str(report_path), "--quiet",
                     "--connect-timeout", "30", "--settle", "5"],
                    # Files, not pipes: nothing reads a pipe until the replay ends, and a long
                    # run's output filled one and blocked the replay for good (session 1).
                    stdout=replay_out, stderr=subprocess.STDOUT)
                rss = [rss0]
                while replay.poll() is None:
                    time.sleep(1.0)
                    if daemon.poll() is None:
                        rss.append(rss_mb(daemon.pid))
                replay.wait()
                wall = time.perf_counter() - t0
                cpu_daemon = cpu_s(daemon.pid) - cpu0 if daemon.poll() is None else float("nan")
                ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
                cpu_replay = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
                if replay.returncode != 0 or not report_path.exists():
                    replay_out.flush()
                    tail = (tmp_path / f"replay-{tag}.log").read_text(errors="replace")[-2000:]
                    raise RuntimeError(f"replay failed ({replay.returncode}): {tail.strip()}")
            finally:
                _stop(daemon)
                replay_out.close()
            r = json.loads(report_path.read_text())
            lat, dlat = r["latency_ms"], r["daemon_latency_ms"]
            # CPU per second of sending (the daemon idles while the replay settles).
            active = (r.get("rate") or {}).get("send_s") or wall
            st = {"median_us": (lat["p50"] or float("nan")) * 1e3,
                  "p99_us": (lat["p99"] or float("nan")) * 1e3,
                  "min_us": float("nan"), "per_s": r["processed"] / active,
                  "cpu_median_us": cpu_daemon / max(r["processed"], 1) * 1e6, "n": lat["n"]}
            label = ("no decimation" if stride == 1 else f"decimation {stride}") + (
                ", busy poll" if busy_poll else "")
            rep.add("daemon", f"serve <- replay 1000 Hz, {seconds} s, {label}", st, "frame",
                    target=("0 drops, p99 <= 5 ms" if stride == 1 else "daemon < 1 core"),
                    sent=r["sent"], processed=r["processed"], decimated=r["decimated"],
                    dropped=r["dropped"], rejected=r["rejected"],
                    lost_in_transit=r.get("lost_in_transit"),
                    latency_ms=lat, daemon_latency_ms=dlat, rate=r.get("rate"),
                    latency_histogram=r.get("latency_histogram"),
                    daemon_cpu_s=cpu_daemon, replay_cpu_s=cpu_replay, send_s=active,
                    daemon_cpu_cores=cpu_daemon / active, replay_cpu_cores=cpu_replay / active,
                    daemon_rss_mb_start=rss[0], daemon_rss_mb_end=rss[-1],
                    daemon_rss_mb_max=max(rss), daemon_rss_mb_per_s=[round(x, 1) for x in rss],
                    wall_s=wall)


def bench_record(rep: Report, model, quick: bool, seconds: float | None = None) -> None:
    """``flexstate record``. In process: the recorder's cost per 256x256 frame (validate, order
    by capture time, lossless write) beside the FFV1 writer alone on the same frames. Live:
    the recorder beside the daemon (decimation 3), both fed at 1000 Hz by the replay client:
    did it write every frame, holes in the numbering, CPU of each process."""
    import shutil
    import uuid

    import zenoh

    from flexstate.io.data import VideoWriter, read_frames
    from flexstate.io.persist import save_model
    from flexstate_clients import wire
    from flexstate_clients.record import Recorder, read_recording
    from flexstate_clients.zenoh_args import free_port, zenoh_config

    n = 200 if quick else 1000
    frames = cloth_frames(n, 256, seed=5)
    payloads = [f.tobytes() for f in frames]
    metas = [wire.frame_meta(i, i * 1_000_000, 256, 256) for i in range(n)]
    with tempfile.TemporaryDirectory(prefix="flexstate-bench-record-") as tmp:
        tmp_path = Path(tmp)

        def recorder() -> None:
            out = tmp_path / "rec"
            rec = Recorder(out, grace_s=0.0)
            rec.on_episode(wire.episode_msg("start", "e", 0, "a"), 0.0)
            for payload, meta in zip(payloads, metas, strict=True):
                rec.on_frame(payload, meta, 0.0)
                rec.poll(0.0)
            rec.on_episode(wire.episode_msg("end", "e", n * 1_000_000), 0.0)
            rec.close()
            shutil.rmtree(out)

        def writer_alone() -> None:
            with VideoWriter(tmp_path / "alone.avi", 1000.0, (256, 256)) as w:
                for f in frames:
                    w.write(f)
            (tmp_path / "alone.avi").unlink()

        def png(level: int) -> Callable[[], None]:
            def write() -> None:   # the other lossless format the datasets take: a frame folder
                folder = tmp_path / f"png{level}"
                folder.mkdir()
                for i, f in enumerate(frames):
                    cv2.imwrite(str(folder / f"{i:06d}.png"), f, [cv2.IMWRITE_PNG_COMPRESSION, level])
                shutil.rmtree(folder)
            return write

        st = compare({"record": recorder, "writer": writer_alone, "png0": png(0), "png1": png(1)},
                     rounds=2 if quick else 5, items=n)
        rep.add("record", "Recorder: check, order, write a 256x256 frame", st["record"], "frame",
                vs={"the FFV1 writer alone": st["writer"], "PNG level 0": st["png0"],
                    "PNG level 1": st["png1"]})

        seconds = int(seconds or (5 if quick else 30))
        model_path = tmp_path / "bench.flexmodel"
        save_model(model, model_path)
        data = write_dataset(tmp_path / "data", 1, 500, 256, seed=900)   # 2 x 500 frames = 1 s
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        prefix = f"bench{uuid.uuid4().hex[:6]}"
        out, report_path = tmp_path / "recorded", tmp_path / "report.json"
        logs = {k: open(tmp_path / f"{k}.log", "wb") for k in ("record", "replay")}
        daemon = _serve(model_path, endpoint, prefix, 3, False, tmp_path / "daemon.log")
        rec = subprocess.Popen(
            [sys.executable, "-m", "flexstate_service.cli", "record", "-o", str(out),
             "--episodes", str(2 * seconds), "-e", endpoint, "--prefix", prefix, "--cam", "cam0"],
            stdout=logs["record"], stderr=subprocess.STDOUT)
        try:
            keys = wire.Keys(prefix, "cam0")
            with zenoh.open(zenoh_config(None, role="client", connect=[endpoint])) as session:
                t_end = time.monotonic() + 60
                while not any(r.ok is not None for r in session.liveliness().get(keys.recorder, timeout=0.5)):
                    if time.monotonic() > t_end or rec.poll() is not None:
                        raise RuntimeError("the recorder did not come up: "
                                           + (tmp_path / "record.log").read_text(errors="replace")[-2000:])
                    time.sleep(0.2)
            cpu_d0, cpu_r0 = cpu_s(daemon.pid), cpu_s(rec.pid)
            replay = subprocess.run(
                [sys.executable, "-m", "flexstate_service.cli", "replay", str(data), "-e", endpoint,
                 "--prefix", prefix, "--cam", "cam0", "--rate", "1000", "--loop", str(seconds),
                 "--report", str(report_path), "--quiet", "--connect-timeout", "30", "--settle", "5"],
                stdout=logs["replay"], stderr=subprocess.STDOUT)
            cpu_d = cpu_s(daemon.pid) - cpu_d0
            cpu_r = cpu_s(rec.pid) - cpu_r0
            rec.wait(60)
            if replay.returncode != 0 or rec.returncode != 0:
                raise RuntimeError(f"replay {replay.returncode}, record {rec.returncode}: "
                                   + (tmp_path / "record.log").read_text(errors="replace")[-2000:])
        finally:
            _stop(rec)
            _stop(daemon)
            for f in logs.values():
                f.close()
        r = json.loads(report_path.read_text())
        m = read_recording(out)
        active = (r.get("rate") or {}).get("send_s") or seconds
        # What the files hold, read back: the writer can drop frames without a word.
        recorded = sum(len(read_frames(out / x["path"])) for x in m["sequences"])
        lat = r["latency_ms"]
        st = {"median_us": (lat["p50"] or float("nan")) * 1e3, "p99_us": (lat["p99"] or float("nan")) * 1e3,
              "min_us": float("nan"), "per_s": recorded / active,
              "cpu_median_us": cpu_r / max(recorded, 1) * 1e6, "n": recorded}
        rep.add("record", f"record beside serve <- replay 1000 Hz, {seconds} s, decimation 3", st, "frame",
                target="every frame written", sent=r["sent"], recorded=recorded,
                seq_gaps=sum(x["seq_gaps"] for x in m["sequences"]), sequences=len(m["sequences"]),
                recorder_counters=m["runs"][-1]["counters"], video_fps=sorted({x["video_fps"] for x in m["sequences"]}),
                dropped=r["dropped"], latency_ms=lat, recorder_cpu_cores=cpu_r / active,
                daemon_cpu_cores=cpu_d / active, send_s=active)


# -- main ---------------------------------------------------------------------------------------
def _daemon_runs(args: argparse.Namespace) -> tuple[tuple[int, bool], ...]:
    """(stride, busy_poll) of each daemon run, from --daemon-strides and --daemon-busy-poll."""
    strides = tuple(int(x) for x in args.daemon_strides.split(","))
    mode = args.daemon_busy_poll
    runs = []
    if mode in (None, "off", "both"):
        runs += [(st, False) for st in strides]
    if mode in ("on", "both"):
        runs += [(st, True) for st in strides]
    elif mode is None and 1 in strides:
        runs.append((1, True))           # the setting for every frame at 1 kHz
    return tuple(runs)


# Section name -> how it runs, given the report, the benchmark model and the flags.
SECTIONS: dict[str, Callable[[Report, Any, argparse.Namespace], None]] = {
    "features": lambda rep, model, args: bench_features(rep, model, args.quick),
    "gmm": lambda rep, model, args: bench_gmm(rep, model, args.quick),
    "filter": lambda rep, model, args: bench_filter(rep, model, args.quick),
    "score": lambda rep, model, args: bench_score(rep, model, args.quick),
    "flex": lambda rep, model, args: bench_flex(rep, model, args.quick),
    "train": lambda rep, model, args: bench_train(rep, args.quick, rep.backend),
    "daemon": lambda rep, model, args: bench_daemon(rep, args.quick, model, args.daemon_seconds,
                                                    _daemon_runs(args)),
    "record": lambda rep, model, args: bench_record(rep, model, args.quick),
    "events": lambda rep, model, args: bench_events(rep, model, args.quick),
}
PER_BACKEND = ("features", "filter", "score", "flex", "train")   # measured on numpy and numba


def bench_events(rep: Report, model, quick: bool) -> None:
    """The fold-event method (``flexstate.methods.events.events``, what ``train --preset static`` may serve)
    on a simulated T-shirt fold (``flexstate.sim.static``, 256x256): its per-frame work (the
    episode's ``evidence``: an area resize to 64x64, one frame a call) beside the flex
    silhouette numbers of the same frames, and the work at the episode's end (the four event
    numbers of the whole episode, once) beside a plain numpy resize of the same frames."""
    import cv2

    from flexstate.methods.events.eventmethod import EventMethodModel
    from flexstate.methods.events.events import event_features, small_frames
    from flexstate.methods.flex.silhouette import SilhouetteTracker
    from flexstate.sim import static as sim_static

    p = sim_static.StaticParams.sample(np.random.default_rng(3), "good_fold", scene_seed=1)
    frames, _ = sim_static.simulate_sequence(p, np.random.default_rng(4))
    frames = frames[:120] if quick else frames
    T = len(frames)
    X = np.array([[5, 1, 0, .05], [5, 1, 0, .08], [5, .9, 0, .06], [4, 0, 0, .6], [5, .5, 1, .1], [5, .5, 0, .5]])
    ev_model = EventMethodModel.fit_from_features(X, np.array([0, 0, 0, 1, 1, 1]), actions=("good", "bad"))
    rounds = 3 if quick else 10

    def events_evidence():
        ep = ev_model.new_episode()
        for t in range(T):
            ep.evidence(frames[t:t + 1])

    def silhouette_evidence():
        tr = SilhouetteTracker(polarity="bright")
        for t in range(T):
            tr.update(frames[t:t + 1])

    res = compare({"events": events_evidence, "silhouettes": silhouette_evidence}, rounds=rounds, items=T)
    rep.add("events", "episode evidence (64x64 area resize), one frame a call", res["events"], "frame",
            vs={"flex silhouette numbers, one frame a call": res["silhouettes"]}, target="<= 50 us")
    rep.add("events", "  flex: silhouette numbers, one frame a call", res["silhouettes"], "frame")
    small = small_frames(frames)

    def numpy_resize():        # the plain alternative to the final pass's first step
        frames.reshape(T, 64, 4, 64, 4).mean((2, 4))

    res = compare({"features": lambda: event_features(small), "numpy": numpy_resize,
                   "cv2": lambda: [cv2.GaussianBlur(f.astype(np.float32), (5, 5), 1.0) for f in small]},
                  rounds=rounds, items=T)
    rep.add("events", f"event numbers at the episode's end, per frame of a {T}-frame episode", res["features"],
            "frame", vs={"numpy 4x4 mean of the full frames": res["numpy"]})
    rep.add("events", "  the blur alone (cv2.GaussianBlur 5x5 at 64x64)", res["cv2"], "frame")
    rep.notes["events episode"] = f"{T} frames; the end-of-episode pass takes {res['features']['median_us'] * T / 1e3:.0f} ms"
    # The folded-shape reader (flexstate.methods.events.foldshape): the same per-frame evidence, then
    # its folds frame by frame (FoldWatch.add: the mask, and at a plateau's first frame the stage's
    # numbers) and the end's numbers from what it kept; all of it at once is shape_features.
    from flexstate.methods.events.foldshape import FoldWatch, shape_features

    def watch_frames():
        w = FoldWatch()
        for f in small:
            w.add(f)

    res = compare({"watch": watch_frames}, rounds=rounds, items=T)
    rep.add("events", "folded shape frame by frame (FoldWatch.add: mask, stages), one frame a call", res["watch"],
            "frame", target="<= 50 us")

    res = compare({"shape": lambda: shape_features(small), "events": lambda: event_features(small)},
                  rounds=rounds, items=T)
    rep.add("events", f"folded-shape numbers at the episode's end, per frame of a {T}-frame episode", res["shape"],
            "frame", vs={"the fold-event numbers of the same frames": res["events"]})
    rep.notes["shape episode"] = f"{T} frames; the end-of-episode pass takes {res['shape']['median_us'] * T / 1e3:.0f} ms"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="fewer rounds and smaller data (a smoke run)")
    p.add_argument("--out", type=Path, default=None,
                   help="JSON to write (default bench/results/<today, UTC>/run-<sections>[-quick].json)")
    p.add_argument("--daemon-strides", default="1,3", metavar="N,N",
                   help="decimations of the daemon runs (default 1,3)")
    p.add_argument("--daemon-seconds", type=float, default=None, metavar="S",
                   help="length of each daemon run (default 60, --quick 10; 600 for the RSS check)")
    p.add_argument("--daemon-busy-poll", default=None, choices=["off", "on", "both"],
                   help="daemon runs with --busy-poll (spins instead of sleeping between frames): "
                        "off, on, or both (default: the strides sleeping, plus stride 1 busy "
                        "polling when 1 is among them)")
    p.add_argument("--only", default=",".join(SECTIONS),
                   help=f"comma-separated sections to run: {','.join(SECTIONS)}")
    args = p.parse_args(argv)
    only = [s.strip() for s in args.only.split(",") if s.strip()]
    bad = sorted(set(only) - set(SECTIONS))
    if bad:
        p.error(f"unknown section(s): {', '.join(bad)}")
    if args.out is None:
        name = "all" if set(only) == set(SECTIONS) else "-".join(only)
        args.out = (REPO / "bench" / "results" / time.strftime("%Y-%m-%d", time.gmtime())
                    / f"run-{name}{'-quick' if args.quick else ''}.json")
    rep = Report()
    info = machine_info()
    print(f"# {info['cpu']}, {info['cores']} cores; python {info['python']}, numpy {info['numpy']}, "
          f"opencv {info['opencv']}; backends {', '.join(info['backends_measured'])}", flush=True)
    from flexstate import accel

    t0 = time.perf_counter()
    failed: list[str] = []
    model = bench_model(args.quick) if set(only) - {"train"} else None
    for section in only:
        # The hot paths run on each backend in turn; the alternatives are measured alongside.
        for be in (backends() if section in PER_BACKEND else [None]):
            if be is not None:
                accel.set_backend(be)
                accel.warm_up()
            rep.backend = be
            try:
                SECTIONS[section](rep, model, args)
            except Exception as exc:  # noqa: BLE001 - one broken section must not lose the others' numbers
                import traceback

                traceback.print_exc()
                rep.notes[f"{section}{f' [{be}]' if be else ''} failed"] = f"{type(exc).__name__}: {exc}"
                failed.append(section)
            print(f"# {section}{f' [{be}]' if be else ''} done ({time.perf_counter() - t0:.0f} s)",
                  file=sys.stderr, flush=True)
        accel.set_backend("auto")
    info["load_average_end"] = list(os.getloadavg())
    print(rep.table())
    for k, v in rep.notes.items():
        print(f"# {k}: {v}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    result = {"machine": info, "quick": args.quick, "sections": only,
              "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "commit": _commit(),
              "rows": rep.rows, "notes": rep.notes}
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"# wrote {args.out}")
    if failed:
        print(f"# sections that failed: {', '.join(failed)} (tracebacks above)", file=sys.stderr)
    return 1 if failed else 0


def _commit() -> str | None:
    try:
        return subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
                              capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


if __name__ == "__main__":
    raise SystemExit(main())
