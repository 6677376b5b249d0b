"""What every bench/results line records about where it was measured: the commit, the machine, its load."""
from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"


def commit(paths: tuple[str, ...] = ()) -> str:
    """Short HEAD, with ``+dirty`` when tracked files (under ``paths``, default all) differ from it."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", *paths], cwd=ROOT,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return (head or "unknown") + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def load() -> str:
    """The 1, 5 and 15 minute load averages: other jobs slow every timing."""
    try:
        return "load " + " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "load unknown"


def machine() -> str:
    return f"{platform.machine()}, {os.cpu_count()} cores"


def append(name: str, title: str, text: str) -> Path:
    """Append ``text`` to ``bench/results/<name>``, starting the file with ``# title`` when it is new."""
    path = RESULTS / name
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        if f.tell() == 0:
            f.write(f"# {title}\n\n")
        f.write(text if text.endswith("\n") else text + "\n")
    return path
