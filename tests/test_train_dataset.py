"""Demonstration windows: history/chunk indices, edge padding, labels, stage filter, provenance hash."""

import h5py
import numpy as np
import pytest
import torch

from srdp_bench.dataset import DemoDataset, write_synthetic_demos
from srdp_bench.provenance import sha256_file


@pytest.fixture()
def tiny(tmp_path):
    # traj 0: T=5 actions, obs[t] = t (+0.1 col), actions[t] = t + 0.5; traj 1: T=7, offset 1000
    return write_synthetic_demos(tmp_path / "tiny.h5", lengths=(5, 7), obs_dim=4, action_dim=3, num_stages=2)


def test_windows_and_edge_padding(tiny):
    ds = DemoDataset(tiny, obs_horizon=2, pred_horizon=4)
    assert len(ds) == 12 and ds.num_trajectories == 2 and (ds.obs_dim, ds.action_dim) == (4, 3)
    first = ds[0]
    assert first["obs"][:, 0].tolist() == [0, 0], "history before the start repeats obs[0]"
    assert first["obs"][0].tolist() == pytest.approx([0, 0.1, 0.2, 0.3])
    assert first["action"][:, 0].tolist() == [0.5, 1.5, 2.5, 3.5]
    w = ds[3]  # traj 0, t = 3
    assert w["obs"][:, 0].tolist() == [2, 3]
    assert w["action"][:, 0].tolist() == [3.5, 4.5, 4.5, 4.5], "past the end repeats the last action"
    assert w["action_pad"].tolist() == [False, False, True, True]
    last = ds[11]  # traj 1, t = 6 (its last action)
    assert last["obs"][:, 0].tolist() == [1005, 1006]
    assert last["action"][:, 0].tolist() == [1006.5] * 4
    assert last["action_pad"].tolist() == [False, True, True, True]
    assert int(last["traj"]) == 1 and int(last["t"]) == 6
    assert ds[-1]["t"] == last["t"]
    with pytest.raises(IndexError):
        ds[12]


def test_labels_travel_with_the_windows(tiny):
    ds = DemoDataset(tiny, obs_horizon=2, pred_horizon=4, label_history=3)
    # traj 0 stage labels (T+1 = 6): [0, 0, 0, 1, 1, 1]; process column 0 = obs index
    w = ds[4]
    assert w["stage"].tolist() == [0, 1, 1]
    assert w["process"][:, 0].tolist() == [2, 3, 4]
    assert w["activity"].shape == (3, 2) and w["activity"][-1].tolist() == [0, 1]
    assert w["obs_long"][:, 0].tolist() == [2, 3, 4] and w["obs"][:, 0].tolist() == [3, 4]
    w3 = ds[3]
    assert w3["action_stage"].tolist() == [1, 1, 1, 1]
    assert w3["action_process"][:, 0].tolist() == [4, 5, 5, 5], "signals measured after each action, clamped"
    assert ds[0]["stage"].tolist() == [0, 0, 0]


def test_get_batch_matches_items(tiny):
    ds = DemoDataset(tiny, obs_horizon=3, pred_horizon=5, label_history=4)
    idx = torch.tensor([0, 5, 11, 3, 3])
    batch = ds.get_batch(idx)
    assert batch["obs"].shape == (5, 3, 4) and batch["action"].shape == (5, 5, 3) and batch["obs_long"].shape == (5, 4, 4)
    for row, i in enumerate(idx.tolist()):
        item = ds[i]
        for k, v in item.items():
            assert torch.equal(batch[k][row], v), k


def test_stage_filter_and_limits(tiny):
    only1 = DemoDataset(tiny, obs_horizon=2, pred_horizon=4, stages=[1])
    assert len(only1) == 5
    assert all(int(only1[i]["stage"][-1]) == 1 for i in range(len(only1)))
    assert DemoDataset(tiny, max_trajectories=1, pred_horizon=4).num_trajectories == 1


def test_provenance_hash_and_format_errors(tiny, tmp_path):
    ds = DemoDataset(tiny, pred_horizon=4)
    rec = ds.data_record()
    assert rec["files"][0]["sha256"] == sha256_file(tiny) and rec["windows"] == 12 and rec["steps"] == 12
    assert ds.meta["env_id"] == "srdp_bench.tasks:CoatingPolishing-v1" and ds.meta["task_version"] == "synthetic-0"
    with h5py.File(tiny, "a") as f:
        f["traj_0"]["actions"][0, 0] = 42.0
    assert DemoDataset(tiny, pred_horizon=4).data_record()["sha256"] != rec["sha256"]
    bad = tmp_path / "bad.h5"
    with h5py.File(bad, "w") as f:
        g = f.create_group("traj_0")
        g.create_dataset("obs", data=np.zeros((4, 2), np.float32))
        g.create_dataset("actions", data=np.zeros((4, 2), np.float32))
    with pytest.raises(ValueError, match="T\\+1"):
        DemoDataset(bad)
    with pytest.raises(FileNotFoundError):
        DemoDataset(tmp_path / "missing.h5")


def test_noise_injected_trajectories_train_on_the_expert_actions(tmp_path):
    path = write_synthetic_demos(tmp_path / "d.h5", lengths=(5, 7))
    with h5py.File(path, "a") as f:                    # traj_1 as a noise-injected one (demos --noise-mm)
        executed0 = f["traj_0/actions"][()]
        label = f["traj_1/actions"][()] - 0.25
        f["traj_1"].create_dataset("expert_actions", data=label)
    ds = DemoDataset(path, obs_horizon=1, pred_horizon=1)
    assert torch.equal(ds.actions[:5], torch.from_numpy(executed0))      # a clean trajectory: its actions
    assert torch.equal(ds.actions[5:], torch.from_numpy(label))          # a noisy one: the expert's own
