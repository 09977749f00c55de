"""The index of a dated folder of bench/multicam.py results: ``index.md`` beside the JSON files.

    python bench/multicam_index.py bench/results/multicam-2026-12-24

One table row per setting (cameras, stride, how the cameras share the daemon, busy-poll, a
flood), over every run of it in the folder's files: the number of runs, the median and the
range (min-max) of the worst camera's capture -> belief p99 by the sender's report and by
the independent subscriber, the worst p50, frames dropped and lost, whether every episode
was decided and every frame accounted for, the daemon's cores and resident set; then every
run with the machine's load average before and after it (and whether it was quiet: the
1-minute load below 1.0 before the run).
"""

from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path
from typing import Any


def _code(r: dict[str, Any]) -> str:
    """The daemon's code: this tree, or the ``--baseline`` checkout (its commit)."""
    code = r.get("daemon_code", "this tree")
    return code if code == "this tree" else "baseline " + code.rsplit(" @ ", 1)[-1]


def _key(r: dict[str, Any]) -> tuple:
    return (r["cams"], r["stride"], r["pipeline"], r["busy_poll"], r.get("flood") is not None,
            r["sender"] + (", a link per camera" if r.get("sender_links") == "cam" else "")
            + (f", daemon at nice {r['daemon_nice']}" if r.get("daemon_nice") else ""), _code(r))


def _mr(xs: list[float], nd: int = 2) -> str:
    xs = [x for x in xs if x == x]   # no NaN
    if not xs:
        return "-"
    if len(xs) == 1:
        return f"{xs[0]:.{nd}f}"
    return f"{statistics.median(xs):.{nd}f} ({min(xs):.{nd}f}-{max(xs):.{nd}f})"


def main(folder: Path) -> int:
    runs, memory = [], []
    for f in sorted(folder.glob("*.json")):
        d = json.loads(f.read_text())
        for r in d.get("runs", []):
            runs.append({**r, "_file": f.name})
        for m in d.get("memory", []):
            memory.append({**m, "_file": f.name})
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for r in runs:
        groups.setdefault(_key(r), []).append(r)
    out = [f"# bench/multicam.py results, {folder.name}", "",
           "Latencies in ms, capture -> belief of the worst camera (under a flood: of the cameras not "
           "flooded); median (min-max) over the runs. `quiet`: runs whose 1-minute load average was "
           "below 1.0 before they started.", "",
           "| cameras | stride | pipeline | busy-poll | flood | sender | daemon code | runs (quiet) | p99 report "
           "| p99 independent | p50 | dropped | lost | all decided | daemon cores | RSS end MB |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for k, rs in sorted(groups.items(), key=lambda kv: (kv[0][0], -kv[0][1], kv[0][4], kv[0][2])):
        cams, stride, pipe, busy, flood, sender, code = k
        quiet = sum(r["load_before"][0] < 1.0 for r in rs)
        rate = ""
        if flood:
            rate = " " + _mr([r["flood"]["rate_hz"] / 1000 for r in rs if r.get("flood")], 0) + "k/s"
        out.append(f"| {cams} | {stride} | {pipe} | {'yes' if busy else 'no'} | {'yes' + rate if flood else 'no'} "
                   f"| {sender} | {code} | {len(rs)} ({quiet}) | {_mr([r['p99_ms_worst_cam'] for r in rs])} "
                   f"| {_mr([r.get('independent_p99_ms_worst_cam', float('nan')) for r in rs])} "
                   f"| {_mr([r['p50_ms_worst_cam'] for r in rs])} | {_mr([r['dropped'] for r in rs], 0)} "
                   f"| {_mr([r['lost_in_transit'] for r in rs], 0)} | {all(r['all_decided'] for r in rs)} "
                   f"| {_mr([r['daemon_cpu_cores'] for r in rs])} | {_mr([r['daemon_rss_mb_end'] for r in rs], 0)} |")
    if memory:
        out += ["", "## Resident set", "", "| cameras | idle MB | after every ring written MB | per extra camera, idle "
                "| per extra camera, after frames | file |", "|---|---|---|---|---|---|"]
        for m in memory:
            out.append(f"| {m['cams']} | {m['rss_mb_idle']} | {m['rss_mb_after_frames']} "
                       f"| {m.get('mb_per_extra_cam_idle', '-')} | {m.get('mb_per_extra_cam_after_frames', '-')} "
                       f"| {m['_file']} |")
    out += ["", "## Every run", "", "| file | setting | p99 report | p99 independent | dropped | lost "
            "| load before | load after |", "|---|---|---|---|---|---|---|---|"]
    for r in runs:
        setting = (f"{r['cams']} cams, stride {r['stride']}, {r['pipeline']}{', busy-poll' if r['busy_poll'] else ''}"
                   f"{', flood' if r.get('flood') else ''}"
                   f"{f', daemon at nice {nice}' if (nice := r.get('daemon_nice')) else ''}"
                   f"{'' if _code(r) == 'this tree' else ', ' + _code(r)}")
        out.append(f"| {r['_file']} | {setting} | {r['p99_ms_worst_cam']:.2f} "
                   f"| {r.get('independent_p99_ms_worst_cam', float('nan')):.2f} | {r['dropped']} "
                   f"| {r['lost_in_transit']} | {r['load_before']} | {r['load_after']} |")
    (folder / "index.md").write_text("\n".join(out) + "\n")
    print(f"wrote {folder / 'index.md'} ({len(runs)} runs)")
    return 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1])))
