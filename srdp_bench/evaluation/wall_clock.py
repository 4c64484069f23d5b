"""How long an evaluation took from start to last row: one entry per ``srdp-eval`` invocation.

Episode rows carry each episode's own ``wall_s``; with several workers their sum is not the time a
user waited. Every invocation that runs episodes appends what it ran and its wall-clock time to
``<out>/wall_clock.json`` (written atomically), so a run resumed over several invocations keeps
them all, and ``python -m srdp_bench.bench --comparison-run DIR`` reports the measured total.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from srdp_bench.evaluation.rows import write_text_atomic
from srdp_bench.evaluation.session import previous_dir

FILE_NAME = "wall_clock.json"


def read_invocations(root: Path) -> list[dict]:
    """The invocations logged under ``root`` (oldest first; ``[]`` when none was)."""
    path = Path(root) / FILE_NAME
    if not path.exists():
        return []
    try:
        data = json.loads(path.read_text())
        entries = data["invocations"]
        if not isinstance(entries, list):
            raise TypeError("invocations is not a list")
        return entries
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: not a wall-clock log ({type(exc).__name__}: {exc})") from None


def record_invocation(root: Path, *, started: float, elapsed_s: float, episodes: int, workers: int,
                      executor: str, policies: list[str], tasks: list[str]) -> dict:
    """Append one invocation (``started``: epoch seconds; ``elapsed_s``: its wall-clock seconds) to
    ``root``'s log and return the entry."""
    entry = {"started": time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(started)),
             "elapsed_s": round(float(elapsed_s), 1), "episodes": int(episodes), "workers": int(workers),
             "executor": executor, "policies": list(policies), "tasks": list(tasks)}
    entries = read_invocations(root) + [entry]
    Path(root).mkdir(parents=True, exist_ok=True)
    write_text_atomic(Path(root) / FILE_NAME, json.dumps({"invocations": entries}, indent=1) + "\n")
    return entry


def set_aside(root: Path) -> Path | None:
    """Move ``root``'s log to ``root/previous/<UTC time>/`` (``--overwrite`` starts a fresh run, and
    its time must not add to the earlier one's); returns where it went, None when there was none."""
    path = Path(root) / FILE_NAME
    if not path.exists():
        return None
    dest = previous_dir(root)
    os.rename(path, dest / FILE_NAME)
    return dest


def measured_total(root: Path) -> dict | None:
    """``{"elapsed_s", "episodes", "invocations", "workers"}`` summed over ``root``'s log, or None."""
    entries = read_invocations(root)
    if not entries:
        return None
    return {"elapsed_s": round(sum(float(e["elapsed_s"]) for e in entries), 1),
            "episodes": sum(int(e["episodes"]) for e in entries), "invocations": len(entries),
            "workers": sorted({int(e["workers"]) for e in entries})}
