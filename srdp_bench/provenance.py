"""Provenance of a run: git state, hardware, library versions, the command line, file hashes.

Light on purpose (no torch/mani_skill import: versions come from the installed distributions), so
that the leaderboard tooling and the harness can call it cheaply.

    from srdp_bench.provenance import collect
    collect(argv=sys.argv, checkpoint="srdp_bench/data/checkpoints/dp_coating.pt")
    # {"git": {"commit", "dirty"}, "package_version", "hardware": {...}, "versions": {...},
    #  "command": "python -m srdp_bench.eval ...", "checkpoint": {"path", "sha256"} | None}

``collect`` is the layout a run's ``run.json`` may carry under ``"provenance"``; the leaderboard
(:mod:`srdp_bench.leaderboard`) reads it from there and captures what is missing when the run is
added (and says so in the record).
"""

from __future__ import annotations

import hashlib
import os
import platform
import shlex
import subprocess
import sys
from importlib import metadata
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
#: distribution name -> key in ``versions``
LIBRARIES = {"torch": "torch", "mani-skill": "mani_skill", "sapien": "sapien", "numpy": "numpy", "gymnasium": "gymnasium",
             "scipy": "scipy", "osqp": "osqp", "daqp": "daqp", "qpsolvers": "qpsolvers"}   # the last four: SRDP's projection


def sha256_file(path: Path | str, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _git(args: list[str], cwd: Path) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout if out.returncode == 0 else None


def git_state(repo: Path | str | None = None) -> dict:
    """``{"commit": 40-hex or None, "dirty": bool or None}`` of the checkout holding this package.

    ``dirty`` counts modified tracked files and untracked files that git does not ignore (a new
    module changes what runs). ``None`` where there is no git checkout (an installed wheel).
    """
    repo = Path(repo) if repo is not None else REPO_ROOT
    if not (repo / ".git").exists():
        return {"commit": None, "dirty": None}
    commit = _git(["rev-parse", "HEAD"], repo)
    status = _git(["status", "--porcelain"], repo)
    return {"commit": commit.strip() if commit else None, "dirty": bool(status.strip()) if status is not None else None}


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def hardware() -> dict:
    """CPU model, logical cores (and those this process may use), machine, OS; GPU if torch is loaded."""
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = os.cpu_count() or 1
    gpu = None
    torch = sys.modules.get("torch")        # never import torch here just to look
    if torch is not None:
        try:
            if torch.cuda.is_available():
                gpu = torch.cuda.get_device_name(0)
        except Exception:  # noqa: BLE001 - best effort
            gpu = None
    return {"cpu": _cpu_model(), "cores": int(os.cpu_count() or 1), "usable_cores": int(usable),
            "machine": platform.machine() or "unknown", "os": platform.system() or "unknown", "gpu": gpu}


def _dist_version(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def versions() -> dict:
    """Python and library versions (installed distributions)."""
    out = {"python": platform.python_version()}
    out.update({key: _dist_version(dist) for dist, key in LIBRARIES.items()})
    return out


def package_version() -> str:
    from srdp_bench import __version__

    return __version__


def command(argv: list[str] | None = None, module: str | None = None) -> str:
    """The command line as a shell string: ``python -m MODULE ARGS`` (``module`` given) or ``argv``
    joined, its paths as :func:`shareable_command` shows them."""
    argv = list(sys.argv if argv is None else argv)
    if module:
        return shareable_command(shlex.join(["python", "-m", module, *argv[1:]]))
    return shareable_command(shlex.join(argv))


def shareable_command(cmd: str, home: Path | str | None = None) -> str:
    """``cmd`` with each absolute path argument (also ``--flag=PATH``) shown relative to the
    repository when inside it and as ``~/...`` when under the home folder, so that a record a run
    shares names no one's machine; other arguments are unchanged."""
    home = Path(home or Path.home())

    def shown(arg: str) -> str:
        flag, eq, value = arg.partition("=") if arg.startswith("--") and "=" in arg else ("", "", arg)
        if not value.startswith("/"):
            return arg
        p = Path(value)
        inside = display_path(p)
        if not Path(inside).is_absolute():
            value = inside
        elif p.is_relative_to(home) and home != Path("/"):
            value = "~/" + p.relative_to(home).as_posix()
        return flag + eq + value

    try:
        parts = [shown(x) for x in shlex.split(cmd)]
    except ValueError:        # not shell syntax: leave it as it is
        return cmd
    # as shlex.join, but a plain ``~/...`` stays unquoted, so that a shell still expands it
    return " ".join(x if x.startswith("~/") and shlex.quote(x[2:]) == x[2:] else shlex.quote(x) for x in parts)


def checkpoint_info(path: Path | str | None) -> dict | None:
    """``{"path", "sha256"}`` of a checkpoint file (path relative to the repo when inside it), or None."""
    if path is None:
        return None
    p = Path(path)
    return {"path": display_path(p), "sha256": sha256_file(p)}


def display_path(p: Path | str) -> str:
    p = Path(p)
    try:
        return Path(os.path.relpath(p.resolve(), REPO_ROOT)).as_posix() if p.resolve().is_relative_to(REPO_ROOT) \
            else str(p)
    except (OSError, ValueError):
        return str(p)


def shareable_path(p: Path | str | None) -> str | None:
    """``p`` as a shared file (a checkpoint) may record it: relative when given so, relative to the
    repository when inside it, else the file name only (an absolute path names someone's machine)."""
    if p is None or not Path(p).is_absolute():
        return None if p is None else str(p)
    shown = display_path(p)
    return shown if not Path(shown).is_absolute() else Path(p).name


def collect(argv: list[str] | None = None, *, module: str | None = "srdp_bench.eval",
            checkpoint: Path | str | None = None) -> dict:
    """Everything above in one dict (the ``provenance`` a run's ``run.json`` should carry)."""
    return {"git": git_state(), "package_version": package_version(), "hardware": hardware(),
            "versions": versions(), "command": command(argv, module), "checkpoint": checkpoint_info(checkpoint)}
