"""A process's CPU time and resident set from /proc (Linux): the one copy the benchmarks use."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["cpu_s", "children_cpu_s", "rss_mb"]

_TICK = os.sysconf("SC_CLK_TCK")


def _stat(pid: int) -> list[str]:
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()   # after "(comm)"


def cpu_s(pid: int) -> float:
    """CPU seconds (user + system) the process itself has used."""
    f = _stat(pid)
    return (int(f[11]) + int(f[12])) / _TICK


def children_cpu_s(pid: int) -> float:
    """CPU seconds of its children it has waited for (e.g. the daemon's refit processes)."""
    f = _stat(pid)
    return (int(f[13]) + int(f[14])) / _TICK


def rss_mb(pid: int) -> float:
    """Resident set in MB; NaN once the process is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")
