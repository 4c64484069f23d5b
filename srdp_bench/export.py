"""Dataset export: ``python -m srdp_bench.export lerobot --demos FILE.h5 --out DIR`` (``srdp-export``).

Writes the demonstrations of a demos-CLI file (ManiSkill's ``.h5`` + ``.json``, with srdp-bench's
stage and process labels) as a LeRobot v3.0 dataset, with pyarrow only (``pip install
'srdp-bench[export]'``; the ``lerobot`` package is not needed)::

    DIR/data/chunk-000/file-000.parquet      one row per frame, episodes whole within a file
    DIR/meta/info.json                       codebase_version v3.0, fps, features (dtype, shape, names)
    DIR/meta/stats.json                      min, max, mean, std, count per feature over all frames
    DIR/meta/tasks.parquet                   the task description (index) -> task_index
    DIR/meta/episodes/chunk-000/file-000.parquet   per episode: length, tasks, data file, frame
                                             range, per-episode stats, source trajectory and seed
    DIR/meta/srdp_bench.json                 what LeRobot has no place for: stage names, process
                                             units, the action layout, the source file

Frame t of an episode is observation t of the trajectory with the action taken there (ManiSkill
stores T+1 observations and T actions; the final observation, after the last action, is not a
frame). Features: ``observation.state`` (the flat state), ``action`` (the 18 process commands,
named by the demo's ``action_layout``), the true ``stage`` (``len(stage_names)`` once the workflow
is done), ``activity`` (which stage's activity the robot was doing), ``process`` (measured force
N, feed m/s, spindle rpm, support force N, vibration m), ``next.done`` (last frame) and
``next.success`` (ManiSkill's success flag after the action), plus LeRobot's ``timestamp``,
``frame_index``, ``episode_index``, ``index`` and ``task_index``. ``fps`` is the env's control
frequency. The layout is described in ``docs/export.md``.

The dataset is written into a temporary folder beside ``DIR`` and renamed into place when
complete. An ``--out`` that exists and is not empty is refused unless ``--overwrite``, which moves
it aside to ``DIR.previous-<UTC time>`` first: nothing is deleted. Bad input (a missing, non-HDF5
or label-less demo file, a missing or corrupt JSON, an unusable ``--out``) exits with status 2 and
one line naming the flag or file; pyarrow missing exits with status 1.

One module, over 400 lines, because the LeRobot v3.0 layout (info, episodes, tasks, stats, the
parquet chunks) is written in one pass that shares its indices.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shutil
import sys
import tempfile
import tomllib
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Optional

import numpy as np
import tyro

from srdp_bench import MissingExtraError
from srdp_bench.atomic_io import FolderError, atomic_write_bytes, atomic_write_text, check_writable_folder

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000                 # files per chunk folder (LeRobot's default)
VIDEO_FILE_MB = 200                # LeRobot's default; no videos are written
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
STATS = ("min", "max", "mean", "std", "count")
REQUIRED = ("obs", "actions", "stage", "activity", "process")


class ExportError(ValueError):
    """Bad input for an export; the message names the flag or file and the cause (exit status 2)."""


@dataclass
class LeRobotCmd:
    """Write a demonstration file (ManiSkill .h5 + .json from the demos CLI) as a LeRobot v3.0 dataset."""

    demos: Path
    """demonstration file (.h5, with its .json beside it), e.g. demos/coating/coating_expert.h5"""
    out: Path
    """dataset folder to write; refused if it exists and is not empty, unless --overwrite"""
    overwrite: bool = False
    """move a non-empty --out aside to OUT.previous-<UTC time> first (nothing is deleted)"""
    task_description: Optional[str] = None
    """the task text in meta/tasks.parquet (default: the env id and its stages)"""
    fps: Optional[int] = None
    """frames per second (default: the env's control frequency, from the demo JSON or the task data file)"""
    data_file_mb: int = 100
    """start a new data file once one holds about this many MB of frames (uncompressed; LeRobot's default)"""


# ----------------------------------------------------------------------------- reading the demos
@dataclass
class _Episode:
    key: str
    meta: dict
    cols: dict[str, np.ndarray]

    @property
    def length(self) -> int:
        return len(self.cols["action"])


def _load_json(demos: Path) -> dict:
    path = demos.with_suffix(".json")
    if not path.is_file():
        raise ExportError(f"--demos {demos}: no {path.name} beside it (the demos CLI writes both files)")
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ExportError(f"--demos {demos}: {path.name} is not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("episodes"), list):
        raise ExportError(f"--demos {demos}: {path.name} has no 'episodes' list (not a ManiSkill trajectory file)")
    if not meta["episodes"]:
        raise ExportError(f"--demos {demos}: {path.name} lists no episodes")
    return meta


def _read_episodes(demos: Path, meta: dict) -> list[_Episode]:
    import h5py

    episodes: list[_Episode] = []
    widths: dict[str, tuple] = {}
    try:
        with h5py.File(demos, "r") as f:
            for ep in meta["episodes"]:
                key = f"traj_{ep.get('episode_id')}"
                if key not in f:
                    raise ExportError(f"--demos {demos}: {key}, listed in the JSON, is not in the file")
                g = f[key]
                for name in REQUIRED:
                    if name not in g:
                        hint = " (make the file with python -m srdp_bench.demos)" if name in REQUIRED[2:] else ""
                        raise ExportError(f"--demos {demos}: {key} has no '{name}'{hint}")
                    if not isinstance(g[name], h5py.Dataset):
                        raise ExportError(f"--demos {demos}: {key}/{name} is a group; only flat state "
                                          "observations (obs_mode='state') can be exported")
                obs, act = g["obs"][()], g["actions"][()]
                stage, activity, process = g["stage"][()], g["activity"][()], g["process"][()]
                T = len(act)
                shapes_ok = (act.ndim == 2 and obs.ndim == 2 and T >= 1 and len(obs) == T + 1
                             and stage.shape == (T + 1,) and activity.ndim == 2 and len(activity) == T + 1
                             and process.ndim == 2 and len(process) == T + 1)
                if not shapes_ok:
                    raise ExportError(
                        f"--demos {demos}: {key}: expected obs (T+1, D), actions (T, A) with T >= 1 and labels of "
                        f"length T+1; got obs {obs.shape}, actions {act.shape}, stage {stage.shape}, "
                        f"activity {activity.shape}, process {process.shape}")
                cols = {"observation.state": obs[:T].astype(np.float32), "action": act.astype(np.float32),
                        "stage": stage[:T].astype(np.int64), "activity": activity[:T].astype(bool),
                        "process": process[:T].astype(np.float32)}
                done = np.zeros(T, dtype=bool)
                done[-1] = True
                cols["next.done"] = done
                if "success" in g:
                    success = g["success"][()].astype(bool).reshape(-1)
                    if len(success) != T:
                        raise ExportError(f"--demos {demos}: {key}/success has {len(success)} values for {T} actions")
                    cols["next.success"] = success
                shape = {k: v.shape[1:] for k, v in cols.items()}
                if not widths:
                    widths = shape
                elif shape != widths:
                    raise ExportError(f"--demos {demos}: {key} has features {shape}, the first trajectory {widths}")
                episodes.append(_Episode(key, ep, cols))
    except OSError as exc:
        raise ExportError(f"--demos {demos}: cannot read it ({exc})") from None
    return episodes


def _task_control_freq(task_version: str | None) -> tuple[int | None, str | None]:
    """Control frequency from the installed task data file of ``task_version`` (e.g. coating-1.1),
    read without importing the task package; (None, installed version or None) if it does not match."""
    if not task_version or "-" not in task_version:
        return None, None
    spec = importlib.util.find_spec("srdp_bench.tasks")
    if spec is None or not spec.submodule_search_locations:
        return None, None
    path = Path(list(spec.submodule_search_locations)[0]) / "data" / f"{task_version.rsplit('-', 1)[0]}.toml"
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError):
        return None, None
    if data.get("version") != task_version:
        return None, data.get("version")
    return int(data["control_freq"]), task_version


def _action_layout(meta: dict, action_dim: int) -> list[dict] | None:
    """The demo's ``action_layout``; for files written before it was recorded, the task's own
    (``srdp_bench.demos.action_layout``) when the file is an srdp-bench task's with its 18 values."""
    layout = meta.get("action_layout")
    if isinstance(layout, list) and len(layout) == action_dim and all(isinstance(r, dict) and "name" in r for r in layout):
        return layout
    env_id = str((meta.get("env_info") or {}).get("env_id") or "")
    if env_id.startswith("srdp_bench.tasks:") and action_dim == 18:
        from srdp_bench.demos import action_layout

        return action_layout()
    return None


# ----------------------------------------------------------------------------- stats
def _episode_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    v = x.reshape(len(x), -1).astype(np.float64)
    return {"min": v.min(0), "max": v.max(0), "mean": v.mean(0), "std": v.std(0),
            "count": np.array([len(v)], dtype=np.int64)}


def _aggregate(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Stats over all frames from per-episode stats (weighted means; variances with the spread of the means)."""
    n = np.array([p["count"][0] for p in parts], dtype=np.float64)
    means = np.stack([p["mean"] for p in parts])
    mean = (n[:, None] * means).sum(0) / n.sum()
    var = (n[:, None] * (np.stack([p["std"] for p in parts]) ** 2 + (means - mean) ** 2)).sum(0) / n.sum()
    return {"min": np.min([p["min"] for p in parts], axis=0), "max": np.max([p["max"] for p in parts], axis=0),
            "mean": mean, "std": np.sqrt(np.maximum(var, 0.0)), "count": np.array([int(n.sum())], dtype=np.int64)}


def _jsonable(stats: dict[str, np.ndarray]) -> dict[str, list]:
    return {k: [int(x) for x in v] if k == "count" else [float(x) for x in v] for k, v in stats.items()}


# ----------------------------------------------------------------------------- writing
def _pyarrow():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise MissingExtraError("srdp-export needs pyarrow: pip install 'srdp-bench[export]'") from None
    return pa, pq


def _column(pa, x: np.ndarray):
    if x.ndim == 1:
        return pa.array(x)
    return pa.FixedSizeListArray.from_arrays(pa.array(np.ascontiguousarray(x).reshape(-1)), x.shape[1])


def _write_parquet(path: Path, table) -> None:
    pa, pq = _pyarrow()
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    atomic_write_bytes(path, sink.getvalue().to_pybytes())


def _tasks_table(pa, tasks: list[str]):
    """meta/tasks.parquet as pandas writes it: the task text is the (named) index, ``task_index`` a
    column; the pandas metadata lets ``pandas.read_parquet`` give that index back, as LeRobot expects."""
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
                     "metadata": None},
                    {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
                     "metadata": None}],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    schema = pa.schema([("task_index", pa.int64()), ("task", pa.string())],
                       metadata={b"pandas": json.dumps(pandas_meta).encode()})
    return pa.table({"task_index": list(range(len(tasks))), "task": tasks}, schema=schema)


def _default_task(meta: dict) -> str:
    env_id = str((meta.get("env_info") or {}).get("env_id") or "demonstrations").split(":")[-1]
    stages = meta.get("stage_names") or []
    return f"{env_id}: " + " -> ".join(str(s).replace("_", " ") for s in stages) if stages else env_id


def _robot_type(meta: dict) -> str | None:
    modes = meta["episodes"][0].get("control_mode")
    if isinstance(modes, dict) and modes:
        return "+".join(re.sub(r"-\d+$", "", str(uid)) for uid in modes)
    return None


def _check_out(out: Path, demos: Path, overwrite: bool) -> None:
    try:
        check_writable_folder(out, "--out")
    except FolderError as exc:
        raise ExportError(str(exc)) from None
    if out.is_dir() and demos.resolve().is_relative_to(out.resolve()):
        raise ExportError(f"--out {out}: holds the demo file {demos}; choose another folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise ExportError(f"--out {out}: exists and is not empty; choose another folder, or --overwrite to move it "
                          f"aside to {out.name}.previous-<time>")


def _move_aside(out: Path) -> Path:
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    dest, i = out.with_name(f"{out.name}.previous-{stamp}"), 1
    while dest.exists():
        i += 1
        dest = out.with_name(f"{out.name}.previous-{stamp}-{i}")
    os.rename(out, dest)
    return dest


def export_lerobot(cmd: LeRobotCmd, log=print) -> Path:
    """Write ``cmd.demos`` as a LeRobot v3.0 dataset at ``cmd.out``; returns ``cmd.out``."""
    pa, _ = _pyarrow()
    demos, out = Path(cmd.demos), Path(cmd.out)
    if cmd.fps is not None and cmd.fps < 1:
        raise ExportError(f"--fps must be >= 1, got {cmd.fps}")
    if cmd.data_file_mb < 1:
        raise ExportError(f"--data-file-mb must be >= 1, got {cmd.data_file_mb}")
    import h5py

    if not demos.is_file():
        raise ExportError(f"--demos {demos}: no such file")
    if not h5py.is_hdf5(demos):
        raise ExportError(f"--demos {demos}: not an HDF5 file")
    _check_out(out, demos, cmd.overwrite)
    meta = _load_json(demos)
    episodes = _read_episodes(demos, meta)

    task_version = meta.get("task_version")
    fps = cmd.fps or meta.get("control_freq")
    if not fps:
        fps, installed = _task_control_freq(task_version)
        if not fps:
            why = (f"its task data {task_version} is not the installed {installed}" if installed
                   else f"it names no task data file of srdp-bench ({task_version!r})")
            raise ExportError(f"--demos {demos}: no control_freq in its JSON and {why}; pass --fps")
    fps = int(fps)
    first = episodes[0].cols
    stage_names = list(meta.get("stage_names") or []) or None
    if stage_names and len(stage_names) != first["activity"].shape[1]:
        raise ExportError(f"--demos {demos}: {len(stage_names)} stage_names in the JSON, activity has "
                          f"{first['activity'].shape[1]} columns")
    process_units = meta.get("process_signals") or {}
    process_names = list(process_units) if len(process_units) == first["process"].shape[1] else None
    layout = _action_layout(meta, first["action"].shape[1])
    action_names = [str(r["name"]) for r in layout] if layout else None
    task = cmd.task_description or _default_task(meta)

    names = {"action": action_names, "activity": stage_names, "process": process_names}
    dtypes = {k: {"f": "float32", "i": "int64", "b": "bool"}[v.dtype.kind] for k, v in first.items()}
    features = {k: {"dtype": dtypes[k], "shape": list(v.shape[1:]) or [1], "names": names.get(k)}
                for k, v in first.items()}
    for k, dt in (("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                  ("index", "int64"), ("task_index", "int64")):
        features[k] = {"dtype": dt, "shape": [1], "names": None}

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.partial-"))
    limit = cmd.data_file_mb * 1024 * 1024
    try:
        chunk, file, pending, pending_bytes, n_files = 0, 0, [], 0, 0
        rows, ep_stats, start = [], [], 0

        def flush():
            nonlocal chunk, file, pending, pending_bytes, n_files
            table = pa.concat_tables(pending)
            _write_parquet(tmp / DATA_PATH.format(chunk_index=chunk, file_index=file), table)
            n_files += 1
            pending, pending_bytes = [], 0
            file += 1
            if file == CHUNKS_SIZE:
                chunk, file = chunk + 1, 0

        for i, ep in enumerate(episodes):
            T = ep.length
            cols = dict(ep.cols)
            cols["timestamp"] = (np.arange(T) / fps).astype(np.float32)
            cols["frame_index"] = np.arange(T, dtype=np.int64)
            cols["episode_index"] = np.full(T, i, dtype=np.int64)
            cols["index"] = np.arange(start, start + T, dtype=np.int64)
            cols["task_index"] = np.zeros(T, dtype=np.int64)
            pending.append(pa.table({k: _column(pa, cols[k]) for k in features}))
            pending_bytes += sum(v.nbytes for v in cols.values())
            stats = {k: _episode_stats(cols[k]) for k in features}
            ep_stats.append(stats)
            seed = ep.meta.get("episode_seed", (ep.meta.get("reset_kwargs") or {}).get("seed"))
            success = ep.meta.get("workflow_success", ep.meta.get("success"))
            stage_ok = ep.meta.get("stage_success")
            row = {"episode_index": i, "tasks": [task], "length": T, "data/chunk_index": chunk,
                   "data/file_index": file, "dataset_from_index": start, "dataset_to_index": start + T}
            for k, st in stats.items():
                for s in STATS:
                    row[f"stats/{k}/{s}"] = [int(x) for x in st[s]] if s == "count" else [float(x) for x in st[s]]
            row.update({"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                        "srdp/trajectory": ep.key, "srdp/episode_seed": None if seed is None else int(seed),
                        "srdp/success": None if success is None else bool(success),
                        "srdp/stage_success": ([bool(stage_ok[n]) for n in stage_names]
                                               if isinstance(stage_ok, dict) and stage_names
                                               and all(n in stage_ok for n in stage_names) else None)})
            rows.append(row)
            start += T
            if pending_bytes >= limit:
                flush()
        if pending:
            flush()

        ep_schema = {"srdp/episode_seed": pa.int64(), "srdp/success": pa.bool_(),
                     "srdp/stage_success": pa.list_(pa.bool_())}
        ep_table = pa.table({k: pa.array([r[k] for r in rows], type=ep_schema.get(k)) for k in rows[0]})
        _write_parquet(tmp / EPISODES_PATH.format(chunk_index=0, file_index=0), ep_table)
        _write_parquet(tmp / "meta" / "tasks.parquet", _tasks_table(pa, [task]))
        stats = {k: _jsonable(_aggregate([s[k] for s in ep_stats])) for k in features}
        atomic_write_text(tmp / "meta" / "stats.json", json.dumps(stats, indent=2) + "\n")
        info = {
            "codebase_version": CODEBASE_VERSION, "robot_type": _robot_type(meta),
            "total_episodes": len(episodes), "total_frames": start, "total_tasks": 1,
            "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": cmd.data_file_mb,
            "video_files_size_in_mb": VIDEO_FILE_MB, "fps": fps, "splits": {"train": f"0:{len(episodes)}"},
            "data_path": DATA_PATH, "video_path": None, "features": features,
        }
        atomic_write_text(tmp / "meta" / "info.json", json.dumps(info, indent=4) + "\n")
        from srdp_bench import __version__

        extra = {
            "exporter": f"srdp-bench {__version__} (python -m srdp_bench.export lerobot)",
            "source": {"demos": demos.name, "json": demos.with_suffix(".json").name,
                       "env_id": (meta.get("env_info") or {}).get("env_id"), "task_version": task_version,
                       "source_type": meta.get("source_type"), "source_desc": meta.get("source_desc")},
            "frames": "frame t = observation t of the trajectory and the action taken there; the final "
                      "observation (after the last action) is not a frame",
            "stage_names": stage_names,
            "stage_done_value": len(stage_names) if stage_names else None,
            "process_signals": process_units or None,
            "action_layout": layout, "action_note": meta.get("action_note"), "fps": fps,
        }
        atomic_write_text(tmp / "meta" / "srdp_bench.json", json.dumps(extra, indent=2) + "\n")

        _check_out(out, demos, cmd.overwrite)   # again: the folder may have changed while we wrote
        if out.is_dir():
            if any(out.iterdir()):
                log(f"note: --overwrite: the earlier {out} moved to {_move_aside(out)}")
            else:
                out.rmdir()
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log(f"wrote {out}: LeRobot {CODEBASE_VERSION}, {len(episodes)} episode(s), {start} frames at {fps} fps, "
        f"{n_files} data file(s)")
    return out


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    cmd = tyro.extras.subcommand_cli_from_dict(
        {"lerobot": LeRobotCmd}, args=argv, prog="python -m srdp_bench.export",
        description="Export srdp-bench demonstrations to other dataset formats.")
    try:
        export_lerobot(cmd)
    except ExportError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except MissingExtraError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"error: --out {cmd.out}: cannot write the dataset there ({exc.strerror or exc})", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
