"""``python -m srdp_bench.export lerobot``: a LeRobot v3.0 dataset read back with pyarrow against the
h5 file (shapes, episode boundaries, stats), data files split by size, atomic output, bad input;
and the action layout the demos record (point 7 of issue 18)."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

pa = pytest.importorskip("pyarrow", reason="pyarrow is in the test extra: pip install -e '.[test]'")
pq = pytest.importorskip("pyarrow.parquet")

from srdp_bench import export as E  # noqa: E402
from srdp_bench.dataset import write_synthetic_demos  # noqa: E402

LENGTHS = (5, 7, 4)


def _demo(tmp_path: Path, lengths=LENGTHS, obs_dim=6, action_dim=3, **meta_extra) -> Path:
    path = write_synthetic_demos(tmp_path / "demos" / "coating_expert.h5", lengths=lengths, obs_dim=obs_dim,
                                 action_dim=action_dim, num_stages=2)
    with h5py.File(path, "a") as f:     # a per-step success flag, as ManiSkill records it
        for j, T in enumerate(lengths):
            s = np.zeros(T, bool)
            s[-1] = j != 1
            del f[f"traj_{j}/success"]
            f[f"traj_{j}/success"] = s
    meta = json.loads(path.with_suffix(".json").read_text())
    for ep in meta["episodes"]:
        ep["workflow_success"] = ep["episode_id"] != 1
        ep["stage_success"] = {"stage_0": True, "stage_1": ep["episode_id"] != 1}
    meta.update(meta_extra)
    path.with_suffix(".json").write_text(json.dumps(meta))
    return path


def _export(demos: Path, out: Path, *extra: str) -> int:
    return E.main(["lerobot", "--demos", str(demos), "--out", str(out), *extra])


def _read_data(out: Path) -> pa.Table:
    files = sorted((out / "data").glob("chunk-*/file-*.parquet"))
    assert files, "no data files"
    return pa.concat_tables([pq.read_table(f) for f in files])


def _h5_frames(demos: Path) -> dict[str, np.ndarray]:
    """What the export should hold, straight from the h5: frame t = obs t and the action taken there."""
    cols: dict[str, list] = {k: [] for k in ("observation.state", "action", "stage", "activity", "process", "success")}
    with h5py.File(demos, "r") as f:
        for j in range(len(f)):
            g = f[f"traj_{j}"]
            T = len(g["actions"])
            cols["observation.state"].append(g["obs"][:T])
            cols["action"].append(g["actions"][()])
            cols["stage"].append(g["stage"][:T])
            cols["activity"].append(g["activity"][:T])
            cols["process"].append(g["process"][:T])
            cols["success"].append(g["success"][()])
    return {k: np.concatenate(v) for k, v in cols.items()}


def test_round_trip_shapes_boundaries_and_stats(tmp_path, capsys):
    demos = _demo(tmp_path, control_freq=20)
    out = tmp_path / "lerobot"
    assert _export(demos, out) == 0
    assert "3 episode(s), 16 frames at 20 fps" in capsys.readouterr().out

    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 20
    assert info["total_episodes"] == 3 and info["total_frames"] == sum(LENGTHS) and info["total_tasks"] == 1
    assert info["splits"] == {"train": "0:3"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    feats = info["features"]
    assert feats["observation.state"] == {"dtype": "float32", "shape": [6], "names": None}
    assert feats["action"]["shape"] == [3] and feats["action"]["names"] is None   # no layout for 3 values
    assert feats["activity"] == {"dtype": "bool", "shape": [2], "names": ["stage_0", "stage_1"]}
    assert feats["process"]["names"] == ["a", "b", "c"] and feats["stage"]["dtype"] == "int64"
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index", "next.done", "next.success"):
        assert feats[k]["shape"] == [1], k

    data = _read_data(out)
    assert set(data.column_names) == set(feats)
    want = _h5_frames(demos)
    n = sum(LENGTHS)
    assert data.num_rows == n
    for k in ("observation.state", "action", "activity", "process"):
        got = np.array(data[k].to_pylist())
        assert got.shape == want[k].shape and np.array_equal(got, want[k]), k
    assert np.array_equal(data["stage"].to_numpy(), want["stage"])
    assert np.array_equal(np.array(data["next.success"].to_pylist()), want["success"])
    # episode boundaries
    ep_idx = data["episode_index"].to_numpy()
    assert np.array_equal(ep_idx, np.repeat(np.arange(3), LENGTHS))
    assert np.array_equal(data["frame_index"].to_numpy(), np.concatenate([np.arange(T) for T in LENGTHS]))
    assert np.array_equal(data["index"].to_numpy(), np.arange(n))
    assert np.allclose(data["timestamp"].to_numpy(), data["frame_index"].to_numpy() / 20, atol=1e-6)
    done = np.array(data["next.done"].to_pylist())
    assert np.array_equal(np.flatnonzero(done), np.cumsum(LENGTHS) - 1)
    assert set(data["task_index"].to_pylist()) == {0}

    eps = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    starts = np.concatenate([[0], np.cumsum(LENGTHS)[:-1]])
    for i, (ep, T, s) in enumerate(zip(eps, LENGTHS, starts)):
        assert ep["episode_index"] == i and ep["length"] == T
        assert (ep["dataset_from_index"], ep["dataset_to_index"]) == (s, s + T)
        assert (ep["data/chunk_index"], ep["data/file_index"]) == (0, 0)
        assert ep["srdp/trajectory"] == f"traj_{i}" and ep["srdp/episode_seed"] == i
        assert ep["srdp/success"] is (i != 1) and ep["srdp/stage_success"] == [True, i != 1]
        assert ep["stats/action/count"] == [T]
        assert np.allclose(ep["stats/action/mean"], want["action"][s:s + T].mean(0))
        assert ep["tasks"] == [pq.read_table(out / "meta" / "tasks.parquet")["task"][0].as_py()]

    tasks = pq.read_table(out / "meta" / "tasks.parquet")
    assert tasks.to_pylist() == [{"task_index": 0, "task": "CoatingPolishing-v1: stage 0 -> stage 1"}]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]

    stats = json.loads((out / "meta" / "stats.json").read_text())
    assert set(stats) == set(feats)
    for k in ("observation.state", "action", "process", "activity", "stage"):
        x = want[k].reshape(n, -1).astype(np.float64)
        s = stats[k]
        assert np.allclose(s["min"], x.min(0)) and np.allclose(s["max"], x.max(0)), k
        assert np.allclose(s["mean"], x.mean(0)) and np.allclose(s["std"], x.std(0), atol=1e-9), k
        assert s["count"] == [n]
    assert stats["index"]["max"] == [n - 1]

    extra = json.loads((out / "meta" / "srdp_bench.json").read_text())
    assert extra["stage_names"] == ["stage_0", "stage_1"] and extra["stage_done_value"] == 2
    assert extra["source"]["demos"] == "coating_expert.h5"
    assert not list(tmp_path.glob(".lerobot.partial-*")), "the temporary folder is renamed away"


def test_data_files_are_split_by_size_with_whole_episodes(tmp_path):
    lengths = (3000, 2500, 3500, 2000)   # 4 * 82 bytes a frame: about 0.25-0.3 MB an episode
    demos = _demo(tmp_path, lengths=lengths, obs_dim=12, action_dim=4)
    out = tmp_path / "split"
    assert _export(demos, out, "--fps", "10", "--data-file-mb", "1") == 0
    files = sorted((out / "data").glob("chunk-*/file-*.parquet"))
    assert len(files) >= 2
    eps = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    for ep in eps:   # each episode lies whole in the file its row names
        f = out / E.DATA_PATH.format(chunk_index=ep["data/chunk_index"], file_index=ep["data/file_index"])
        idx = pq.read_table(f, columns=["episode_index", "index"])
        rows = idx["index"].to_numpy()[idx["episode_index"].to_numpy() == ep["episode_index"]]
        assert np.array_equal(rows, np.arange(ep["dataset_from_index"], ep["dataset_to_index"]))
    assert json.loads((out / "meta" / "info.json").read_text())["fps"] == 10
    assert _read_data(out).num_rows == sum(lengths)


def test_an_old_demo_file_gets_the_task_action_layout(tmp_path):
    """A file written before the demos recorded ``action_layout``: 18 values of an srdp-bench task
    are named from the task's layout; fps comes from the task data file when versions match."""
    from srdp_bench.demos import action_layout
    from srdp_bench.tasks.task_config import load_task_config

    cfg = load_task_config("coating")
    demos = _demo(tmp_path, action_dim=18, task_version=cfg.version)
    out = tmp_path / "old"
    assert _export(demos, out) == 0
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["features"]["action"]["names"] == [r["name"] for r in action_layout()]
    assert info["fps"] == cfg.control_freq


def test_action_layout_is_complete_and_in_the_env_docstring():
    import srdp_bench.tasks.polishing_env as pe
    from srdp_bench.demos import action_layout

    layout = action_layout()
    assert [r["index"] for r in layout] == list(range(18))
    names = [r["name"] for r in layout]
    assert len(set(names)) == 18 and names[12:15] == ["omega", "v", "F"]
    units = {r["name"]: r["unit"] for r in layout}
    assert units["p_left.x"] == "m" and units["r_right.z"] == "rad" and units["omega"] == "rpm"
    assert units["v"] == "m/s" and units["F"] == "N" and units["u_vacuum"] == "1"
    assert all(r["frame"] and r["meaning"] for r in layout)
    doc = pe.__doc__
    for stem in ("p_left", "p_right", "r_left", "r_right", "omega", "u_spindle", "u_grip", "u_vacuum", "pd_joint_pos"):
        assert stem in doc, stem


def test_recorded_demos_carry_the_action_layout_and_export_with_it(tmp_path):
    """One real scripted-expert demonstration: the JSON names the 18 actions (with the env's bounds),
    the control frequency and what executes them; the export takes names and fps from there."""
    from srdp_bench.demos import DemoConfig, record

    h5 = record(DemoConfig(task="coating", n=1, out=tmp_path / "demos", seed=21))
    meta = json.loads(h5.with_suffix(".json").read_text())
    layout = meta["action_layout"]
    assert len(layout) == 18 and layout[14]["name"] == "F" and layout[14]["unit"] == "N"
    assert layout[14]["low"] == 0.0 and layout[14]["high"] == 40.0        # tasks/data/coating.toml [action]
    assert layout[13]["high"] == 0.08 and layout[0]["low"] == -0.6         # as written there, not float32 digits
    assert meta["control_freq"] == 20 and "pd_joint_pos" in meta["action_note"]
    assert meta["episodes"][0]["control_mode"]["srdp_panda_gripper-0"] == "pd_joint_pos"
    out = tmp_path / "lerobot"
    assert _export(h5, out) == 0
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["fps"] == 20 and info["robot_type"] == "srdp_panda_gripper+srdp_panda_spindle"
    assert info["features"]["action"]["names"][:3] == ["p_left.x", "p_left.y", "p_left.z"]
    assert info["features"]["observation.state"]["shape"] == [115]
    with h5py.File(h5, "r") as f:
        T = len(f["traj_0/actions"])
        assert info["total_frames"] == T
        assert np.array_equal(np.array(_read_data(out)["action"].to_pylist(), dtype=np.float32), f["traj_0/actions"][()])
    extra = json.loads((out / "meta" / "srdp_bench.json").read_text())
    assert extra["action_layout"] == layout and extra["process_signals"]["force"] == "N"


# ----------------------------------------------------------------------------- bad input
def _err(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


def test_bad_demo_files_exit_2_with_one_line(tmp_path, capsys):
    out = tmp_path / "out"
    assert _export(tmp_path / "nope.h5", out) == 2
    assert "--demos" in (e := _err(capsys)) and "no such file" in e
    txt = tmp_path / "x.h5"
    txt.write_text("not hdf5")
    assert _export(txt, out) == 2
    assert "not an HDF5 file" in _err(capsys)

    demos = _demo(tmp_path, control_freq=20)
    js = demos.with_suffix(".json")
    saved = js.read_text()
    js.write_text("{ broken")
    assert _export(demos, out) == 2
    assert "coating_expert.json is not valid JSON" in _err(capsys)
    js.unlink()
    assert _export(demos, out) == 2
    assert "no coating_expert.json beside it" in _err(capsys)
    js.write_text(saved)

    with h5py.File(demos, "a") as f:
        del f["traj_1/stage"]
    assert _export(demos, out) == 2
    assert "traj_1 has no 'stage'" in _err(capsys)
    assert not out.exists()


def test_fps_must_be_known(tmp_path, capsys):
    demos = _demo(tmp_path)          # task_version synthetic-0, no control_freq
    assert _export(demos, tmp_path / "o") == 2
    assert "pass --fps" in _err(capsys)
    assert _export(demos, tmp_path / "o", "--fps", "0") == 2
    assert "--fps must be >= 1" in _err(capsys)


def test_out_is_refused_when_unusable_or_not_empty_and_overwrite_moves_it_aside(tmp_path, capsys):
    demos = _demo(tmp_path, control_freq=20)
    afile = tmp_path / "afile"
    afile.write_text("x")
    assert _export(demos, afile) == 2
    assert "--out" in (e := _err(capsys)) and "not a folder" in e
    assert _export(demos, demos.parent) == 2
    assert "holds the demo file" in _err(capsys)

    out = tmp_path / "ds"
    out.mkdir()
    (out / "mine.txt").write_text("keep me")
    assert _export(demos, out) == 2
    assert "exists and is not empty" in _err(capsys)
    assert (out / "mine.txt").read_text() == "keep me"

    assert _export(demos, out, "--overwrite") == 0
    assert "moved to" in capsys.readouterr().out
    aside = list(tmp_path.glob("ds.previous-*"))
    assert len(aside) == 1 and (aside[0] / "mine.txt").read_text() == "keep me"
    assert (out / "meta" / "info.json").is_file() and not (out / "mine.txt").exists()

    empty = tmp_path / "empty"
    empty.mkdir()
    assert _export(demos, empty) == 0          # an empty folder is fine


def test_a_failed_export_leaves_nothing_behind(tmp_path, monkeypatch):
    demos = _demo(tmp_path, control_freq=20)
    calls = []

    def boom(path, table):
        calls.append(path)
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(E, "_write_parquet", boom)
    assert _export(demos, tmp_path / "ds") == 2
    assert calls and not (tmp_path / "ds").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".ds.partial-")]
