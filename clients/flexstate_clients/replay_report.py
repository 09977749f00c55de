"""The report of ``flexstate replay``: per-sequence rows and totals from what was sent, what
came back and the daemon's counters, the text table, ``--check``, and the statistics it uses
(latency percentiles and histogram, frame intervals in constant memory).

Pure bookkeeping: no Zenoh, no clocks; :mod:`flexstate_clients.replay` sends and collects and
hands the result here.
"""

from __future__ import annotations

import array
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from ._view import format_table

__all__ = [
    "EpisodeRecord",
    "Received",
    "build_report",
    "report_table",
    "check_report",
    "frame_in_sequence",
    "percentiles",
    "latency_histogram",
    "HISTOGRAM_EDGES_MS",
    "IntervalHistogram",
    "TABLE_ROWS",
]


@dataclass
class EpisodeRecord:
    """One episode sent: its sequence (``path``, ``name``, ``label``), id, what was sent, to which camera."""

    seq: Any
    episode: str
    frames: int = 0
    first_seq: int = 0
    shape: tuple[int, int] = (0, 0)
    cam: str = ""


@dataclass
class Received:
    """What came back from the daemon during a run, as the report needs it."""

    beliefs_per_episode: dict[str, int] = field(default_factory=dict)
    e2e_ms: list[float] = field(default_factory=list)         # capture -> belief received
    at_daemon_ms: list[float] = field(default_factory=list)   # capture -> belief published
    n_beliefs: int = 0
    other_beliefs: int = 0
    undecodable: int = 0
    decisions: list[dict[str, Any]] = field(default_factory=list)


def percentiles(values_ms: Sequence[float]) -> dict[str, float | int | None]:
    """p50/p99/max/mean (ms) and the count; None when there are no values."""
    import numpy as np

    if not len(values_ms):
        return {"p50": None, "p99": None, "max": None, "mean": None, "n": 0}
    a = np.asarray(values_ms, dtype=np.float64)
    p50, p99 = np.percentile(a, [50, 99])
    return {"p50": round(float(p50), 4), "p99": round(float(p99), 4),
            "max": round(float(a.max()), 4), "mean": round(float(a.mean()), 4), "n": int(a.size)}


# Latency histogram buckets (ms, upper edges; the last bucket is everything above 1000 ms).
HISTOGRAM_EDGES_MS = (0.5, 1, 2, 5, 10, 20, 50, 100, 200, 500, 1000)


def latency_histogram(values_ms: Sequence[float]) -> dict[str, list[float] | list[int]]:
    """Counts per bucket: ``counts[i]`` = values in (edges[i-1], edges[i]], the last one > 1 s."""
    import numpy as np

    a = np.asarray(values_ms, dtype=np.float64)
    idx = np.searchsorted(np.asarray(HISTOGRAM_EDGES_MS), a, side="left")
    counts = np.bincount(idx, minlength=len(HISTOGRAM_EDGES_MS) + 1)
    return {"edges_ms": list(HISTOGRAM_EDGES_MS), "counts": [int(c) for c in counts]}


class IntervalHistogram:
    """Frame intervals (ns) counted in log-spaced bins: constant memory and time per frame
    (a list of every interval grows with the run: docs/performance.md, *Small costs behind
    choices in the code*), percentiles within 1 % (a bin's
    upper edge), the count, mean and maximum exact."""

    RATIO = 1.01            # bin width: 1 %
    FLOOR_NS = 1_000        # everything up to 1 us in the first bin
    BINS = 2100             # 1 us * 1.01**2100 > 1000 s: the last bin holds anything longer

    def __init__(self) -> None:
        self.counts = array.array("q", bytes(8 * self.BINS))
        self.n = 0
        self.total_ns = 0
        self.max_ns = 0
        self._log_ratio = math.log(self.RATIO)

    def add(self, ns: int) -> None:
        i = 0 if ns <= self.FLOOR_NS else min(self.BINS - 1, math.ceil(math.log(ns / self.FLOOR_NS) / self._log_ratio))
        self.counts[i] += 1
        self.n += 1
        self.total_ns += ns
        self.max_ns = max(self.max_ns, ns)

    def _quantile_ns(self, q: float) -> float:
        rank, seen = max(1, math.ceil(q * self.n)), 0
        for i, c in enumerate(self.counts):
            seen += c
            if seen >= rank:
                return min(self.FLOOR_NS * self.RATIO ** i, self.max_ns)
        return float(self.max_ns)

    def summary_ms(self) -> dict[str, float | int | None]:
        """What ``percentiles`` gives for a list: p50/p99/max/mean (ms) and the count."""
        if not self.n:
            return {"p50": None, "p99": None, "max": None, "mean": None, "n": 0}
        return {"p50": round(self._quantile_ns(0.5) / 1e6, 4), "p99": round(self._quantile_ns(0.99) / 1e6, 4),
                "max": round(self.max_ns / 1e6, 4), "mean": round(self.total_ns / self.n / 1e6, 4),
                "n": self.n}


def frame_in_sequence(decision: dict[str, Any] | None) -> int | None:
    """The decision's frame counted from the sequence's first frame: the daemon numbers
    frames by seq and says where the episode began (``first_frame``)."""
    if decision is None or not isinstance(decision.get("frame"), int):
        return None
    first = decision.get("first_frame")
    return decision["frame"] - first if isinstance(first, int) else decision["frame"]


def _row(rec: EpisodeRecord, decisions: dict[tuple[str, str], dict[str, Any]],
         per_episode: dict[str, int]) -> dict[str, Any]:
    early = decisions.get((rec.episode, "early"))
    final = decisions.get((rec.episode, "final"))
    first = early or final
    return {
        "path": rec.seq.path,
        "name": rec.seq.name,
        "label": rec.seq.label,
        "episode": rec.episode,
        "cam": rec.cam,
        "frames": rec.frames,
        "first_seq": rec.first_seq,
        "shape": list(rec.shape),
        "beliefs": per_episode.get(rec.episode, 0),
        "decision": first.get("action") if first else None,
        "decision_kind": first.get("kind") if first else None,
        "decision_frame": frame_in_sequence(first),
        "decision_source_frame": first.get("frame") if first else None,
        "decision_probability": first.get("probability") if first else None,
        "final_decision": final.get("action") if final else None,
        "final_frame": frame_in_sequence(final),
        "model_id": (final or first or {}).get("model_id"),
        "correct": (first.get("action") == rec.seq.label)
        if first and rec.seq.label is not None else None,
    }


def _totals(rows: list[dict[str, Any]], sent: int, received: Received, delta: dict[str, int],
            run_id: str) -> dict[str, Any]:
    """The frame accounting, latencies and accuracies of ``rows`` (one camera's or all)."""
    rejected = delta.get("bad", 0) + delta.get("outside_episode", 0)
    processed, decimated, dropped = (delta.get(k, 0) for k in ("processed", "decimated", "dropped"))
    labelled = [s for s in rows if s["label"] is not None]

    def acc(key: str) -> float | None:
        if not labelled:
            return None
        return round(sum(1 for s in labelled if s[key] == s["label"]) / len(labelled), 4)

    return {
        "sent": sent,
        "beliefs_received": received.n_beliefs,
        "processed": processed,
        "decimated": decimated,
        "dropped": dropped,
        "rejected": rejected,
        "received": delta.get("received", 0),
        "lost_in_transit": sent - delta.get("received", 0),
        "accounted": sent == processed + decimated + dropped + rejected,
        "latency_ms": percentiles(received.e2e_ms),
        "latency_histogram": latency_histogram(received.e2e_ms),
        "daemon_latency_ms": percentiles(received.at_daemon_ms),
        "decisions_received": len([d for d in received.decisions
                                   if str(d.get("episode", "")).startswith(run_id)]),
        "accuracy": acc("decision"),
        "final_accuracy": acc("final_decision"),
        "counters_delta": dict(sorted(delta.items())),
        "beliefs_other": received.other_beliefs,
        "undecodable": received.undecodable,
    }


def build_report(records: Sequence[EpisodeRecord], received: dict[str, Received], *, run_id: str,
                 sent: dict[str, int], send_s: float, delta: dict[str, dict[str, int]],
                 status: dict[str, dict[str, Any]], target_hz: float,
                 intervals: IntervalHistogram) -> dict[str, Any]:
    """The report of one run (a JSON-able dict), per camera (dicts keyed by camera id, in the
    order the cameras were given): ``records`` the episodes sent (in order, each with its
    camera), ``received`` what came back, ``sent`` the frames sent, ``delta`` the daemon's
    counters over the run, ``status`` its status before the run.

    One row per camera and sequence; the totals (``sent``, ``processed``, ...) are the sums
    over the cameras, each camera's own in ``cams``; ``accounted`` holds for every camera."""
    cams = list(received)
    decisions: dict[str, dict[tuple[str, str], dict[str, Any]]] = {cam: {} for cam in cams}
    for cam in cams:
        for d in received[cam].decisions:
            decisions[cam].setdefault((str(d.get("episode")), str(d.get("kind"))), d)
    rows = [_row(rec, decisions[rec.cam], received[rec.cam].beliefs_per_episode) for rec in records]
    cam_totals = {cam: {**_totals([r for r in rows if r["cam"] == cam], sent[cam], received[cam], delta[cam],
                                  run_id),
                        "daemon": {k: status[cam].get(k) for k in ("cam", "model_id", "actions", "source")}}
                  for cam in cams}

    everything = Received(
        n_beliefs=sum(received[c].n_beliefs for c in cams),
        other_beliefs=sum(received[c].other_beliefs for c in cams),
        undecodable=sum(received[c].undecodable for c in cams),
        e2e_ms=[v for c in cams for v in received[c].e2e_ms],
        at_daemon_ms=[v for c in cams for v in received[c].at_daemon_ms],
        decisions=[d for c in cams for d in received[c].decisions])
    summed: dict[str, int] = {}
    for c in cams:
        for k, v in delta[c].items():
            summed[k] = summed.get(k, 0) + v
    total = _totals(rows, sum(sent.values()), everything, summed, run_id)
    total["accounted"] = total["accounted"] and all(t["accounted"] for t in cam_totals.values())
    achieved = 1e9 * intervals.n / intervals.total_ns if intervals.total_ns else None
    order = ("sent", "beliefs_received", "processed", "decimated", "dropped", "rejected", "received",
             "lost_in_transit", "accounted", "latency_ms", "latency_histogram", "daemon_latency_ms")
    return {
        **{k: total[k] for k in order},
        "rate": {   # one schedule: every camera at this rate
            "target_hz": target_hz or None,
            "achieved_hz": round(achieved, 3) if achieved else None,
            "interval_ms": intervals.summary_ms(),
            "send_s": round(send_s, 3),
        },
        "sequences": rows,
        **{k: v for k, v in total.items() if k not in order},
        "seq": "global: 0.. over the whole run, across episodes and loops",
        "run_id": run_id,
        "daemon": cam_totals[cams[0]]["daemon"],
        "cams": cam_totals,
    }


# Rows of the per-sequence table in the text report; a long --loop run has thousands.
TABLE_ROWS = 40


def report_table(report: dict[str, Any], max_rows: int = TABLE_ROWS) -> str:
    """The report as text: a summary block and one row per sequence (the first ``max_rows``;
    every sequence is in the JSON report)."""
    lat, dlat, rate = report["latency_ms"], report["daemon_latency_ms"], report["rate"]
    hist = report["latency_histogram"]

    def ms(v: Any) -> str:
        return "-" if v is None else f"{v:.3f}"

    lines = [
        f"frames sent        {report['sent']}   (daemon received {report['received']})",
        f"  processed        {report['processed']}",
        f"  decimated        {report['decimated']}",
        f"  dropped          {report['dropped']}",
        f"  rejected         {report['rejected']}",
        f"  accounted        {'yes' if report['accounted'] else 'NO'}",
        f"beliefs received   {report['beliefs_received']}",
        f"rate               target {rate['target_hz'] or 'max'} Hz, achieved "
        f"{rate['achieved_hz'] if rate['achieved_hz'] is not None else '-'} Hz "
        f"(interval p99 {ms(rate['interval_ms']['p99'])} ms)",
        f"latency capture->belief received   p50 {ms(lat['p50'])}  p99 {ms(lat['p99'])}  "
        f"max {ms(lat['max'])} ms",
        f"latency capture->belief published  p50 {ms(dlat['p50'])}  p99 {ms(dlat['p99'])}  "
        f"max {ms(dlat['max'])} ms",
        "latency histogram  " + "  ".join(
            f"{'<=' if i < len(hist['edges_ms']) else '>'}{hist['edges_ms'][min(i, len(hist['edges_ms']) - 1)]:g}ms:{c}"
            for i, c in enumerate(hist["counts"]) if c),
        "",
    ]
    cams = report.get("cams") or {}
    several = len(cams) > 1
    if several:   # each camera's own accounting; the lines above are their sums
        lines[-1:-1] = [f"camera {cam:<11} sent {t['sent']}, processed {t['processed']}, decimated "
                        f"{t['decimated']}, dropped {t['dropped']}, rejected {t['rejected']}, accounted "
                        f"{'yes' if t['accounted'] else 'NO'}; beliefs {t['beliefs_received']}, "
                        f"latency p99 {ms(t['latency_ms']['p99'])} ms"
                        for cam, t in cams.items()]
    rows = [[s["name"], *([s["cam"]] if several else []), s["label"], s["frames"], s["beliefs"],
             s["decision"], s["decision_kind"], s["decision_frame"], s["final_decision"],
             "-" if s["correct"] is None else ("yes" if s["correct"] else "no")]
            for s in report["sequences"][:max_rows]]
    lines.append(format_table(["sequence", *(["cam"] if several else []), "label", "frames", "beliefs",
                               "decision", "kind", "at frame", "final", "right"], rows))
    if len(report["sequences"]) > max_rows:
        lines.append(f"... and {len(report['sequences']) - max_rows} more {'rows' if several else 'sequences'} "
                     "(all of them in --report FILE / --json)")
    if report["accuracy"] is not None:
        lines.append(f"\naccuracy {report['accuracy']:.3f} (first decision), "
                     f"{report['final_accuracy']:.3f} (final)")
    learning = report.get("learning")
    if learning is not None:
        if learning.get("enabled"):
            lines.append(f"outcomes sent {report['outcomes_sent']}: learnt {learning['learnt']}, rejected "
                         f"{learning['rejected']} {learning['rejected_reasons'] or ''}, refits {learning['refits']}; "
                         f"model now {learning['model_id']}")
        else:
            lines.append(f"outcomes sent {report['outcomes_sent']}: the daemon does not learn (no `serve --learn`)")
    return "\n".join(lines)


def check_report(report: dict[str, Any]) -> list[str]:
    """What a clean run promises, as a list of failures (empty: all good); with several
    cameras, for each of them (their sums could hide one camera's loss behind another's)."""
    cams = report.get("cams") or {}
    several = len(cams) > 1
    scopes = [(f"{cam}: ", t) for cam, t in cams.items()] if several else [("", report)]
    problems = []
    for where, t in scopes:
        if not t["accounted"]:
            problems.append(f"{where}sent != processed + decimated + dropped + rejected")
        if t["beliefs_received"] != t["processed"]:
            problems.append(f"{where}{t['beliefs_received']} beliefs for {t['processed']} "
                            "processed frames")
    missing = [f"{s['name']} on {s['cam']}" if several else s["name"]
               for s in report["sequences"] if s["final_decision"] is None]
    if missing:
        problems.append(f"no final decision for {', '.join(missing)}")
    return problems
