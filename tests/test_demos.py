"""Demonstration files: ManiSkill trajectory format, stage labels, determinism, replay."""

import json
import subprocess
import sys

import h5py
import numpy as np
import pytest

from srdp_bench.demos import PROCESS_SIGNALS, DemoConfig, record


@pytest.fixture(scope="module")
def demo_dirs(tmp_path_factory):
    dirs = []
    for name in ("a", "b"):
        out = tmp_path_factory.mktemp(f"demo_{name}")
        record(DemoConfig(task="coating", n=1, out=out, seed=21))
        dirs.append(out)
    return dirs


def test_files_carry_stage_labels_and_process_signals(demo_dirs):
    out = demo_dirs[0]
    meta = json.loads((out / "coating_expert.json").read_text())
    assert meta["env_info"]["env_id"] == "srdp_bench.tasks:CoatingPolishing-v1"
    assert [e["episode_seed"] for e in meta["episodes"]] == [21]
    assert meta["episodes"][0]["workflow_success"] is True
    with h5py.File(out / "coating_expert.h5", "r") as f:
        traj = f["traj_0"]
        n_obs = len(traj["actions"]) + 1
        stage, process = traj["stage"][()], traj["process"][()]
        assert len(stage) == n_obs and process.shape == (n_obs, len(PROCESS_SIGNALS))
        assert list(traj["process"].attrs["names"]) == list(PROCESS_SIGNALS)
        assert stage[0] == 0 and stage[-1] == len(meta["stage_names"])
        assert np.all(np.diff(stage) >= 0), "the true stage never goes back"
        assert set(np.unique(stage)) == set(range(len(meta["stage_names"]) + 1))
        assert "task" in traj["env_states"]
    assert not list(out.glob(".partial-*")), "temporary files are renamed away"


def test_same_seed_gives_the_same_demonstration(demo_dirs):
    with h5py.File(demo_dirs[0] / "coating_expert.h5", "r") as fa, h5py.File(demo_dirs[1] / "coating_expert.h5", "r") as fb:
        assert np.array_equal(fa["traj_0/actions"][()], fb["traj_0/actions"][()])
        assert np.array_equal(fa["traj_0/stage"][()], fb["traj_0/stage"][()])


def test_demos_replay_with_env_states_to_the_same_success(demo_dirs):
    path = demo_dirs[0] / "coating_expert.h5"
    proc = subprocess.run([sys.executable, "-m", "mani_skill.trajectory.replay_trajectory", "--traj-path", str(path),
                           "--use-env-states"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "1/1=100.00%" in proc.stdout + proc.stderr


def test_noise_injected_demos_record_the_expert_commands_beside_the_executed_ones(tmp_path):
    record(DemoConfig(task="coating", n=1, out=tmp_path, seed=22, noise_mm=2.0))
    meta = json.loads((tmp_path / "coating_expert.json").read_text())
    assert meta["noise_mm"] == 2.0
    with h5py.File(tmp_path / "coating_expert.h5", "r") as f:
        executed, label = f["traj_0/actions"][()], f["traj_0/expert_actions"][()]
    assert executed.shape == label.shape
    off = np.abs(executed[:, :6] - label[:, :6]).mean()
    assert 0.5e-3 < off < 4e-3, "position targets differ by the injected millimetres"
    assert np.array_equal(executed[:, 15:], label[:, 15:]), "tool modes are never perturbed"


def test_spindle_arm_noise_leaves_the_support_arm_on_the_expert_commands(tmp_path):
    record(DemoConfig(task="coating", n=1, out=tmp_path, seed=23, noise_mm=4.0, noise_arms="spindle", keep_failed=True))
    meta = json.loads((tmp_path / "coating_expert.json").read_text())
    assert meta["noise_mm"] == 4.0 and meta["noise_arms"] == "spindle"
    with h5py.File(tmp_path / "coating_expert.h5", "r") as f:
        executed, label = f["traj_0/actions"][()], f["traj_0/expert_actions"][()]
    assert np.array_equal(executed[:, 0:3], label[:, 0:3]) and np.array_equal(executed[:, 6:9], label[:, 6:9])
    assert np.abs(executed[:, 3:6] - label[:, 3:6]).mean() > 1e-3, "the spindle arm's targets carry the noise"


def test_bad_options_are_rejected_with_the_valid_names():
    with pytest.raises(ValueError, match="valid: coating"):
        DemoConfig(task="cavity")
    with pytest.raises(ValueError, match="--n must be >= 1"):
        DemoConfig(n=0)
    with pytest.raises(ValueError, match="--noise-mm"):
        DemoConfig(noise_mm=-1.0)
    with pytest.raises(ValueError, match="--noise-arms must be one of both, spindle, gripper"):
        DemoConfig(noise_mm=2.0, noise_arms="left")
    with pytest.raises(ValueError, match="--noise-arms needs --noise-mm"):
        DemoConfig(noise_arms="spindle")


def test_inner_cavity_demo_carries_labels_and_replays(tmp_path):
    record(DemoConfig(task="inner", n=1, out=tmp_path, seed=31))
    meta = json.loads((tmp_path / "inner_expert.json").read_text())
    assert meta["env_info"]["env_id"] == "srdp_bench.tasks:InnerCavityFinishing-v1"
    with h5py.File(tmp_path / "inner_expert.h5", "r") as f:
        stage = f["traj_0/stage"][()]
        assert set(np.unique(stage)) == set(range(len(meta["stage_names"]) + 1))
    proc = subprocess.run([sys.executable, "-m", "mani_skill.trajectory.replay_trajectory", "--traj-path",
                           str(tmp_path / "inner_expert.h5"), "--use-env-states"], capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "1/1=100.00%" in proc.stdout + proc.stderr
