"""The worked-example baseline ``bc-mlp``: training on demo files, checkpoint, loading, errors, CLI."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import h5py
import numpy as np
import pytest
import torch
from gymnasium.spaces import Box

from srdp_bench.baselines import bc_mlp
from srdp_bench.policies import PolicyLoadError, make_policy

REPO = Path(__file__).resolve().parent.parent


def write_demos(path: Path, n: int = 4, T: int = 40, D: int = 6, A: int = 4, seed: int = 0) -> Path:
    """Demo file in the demos CLI's layout: actions a linear function of the observation."""
    rng = np.random.default_rng(seed)
    W = rng.standard_normal((D, A)).astype(np.float32)
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        for j in range(n):
            obs = rng.uniform(-2, 2, (T + 1, D)).astype(np.float32)
            g = f.create_group(f"traj_{j}")
            g.create_dataset("obs", data=obs, compression="gzip")
            g.create_dataset("actions", data=obs[:-1] @ W + 3.0, compression="gzip")
    path.with_suffix(".json").write_text(json.dumps({"env_info": {"env_id": "srdp_bench.tasks:Toy-v1"}}))
    return path


def fake_env(D: int, A: int, env_id: str = "Toy-v1"):
    u = SimpleNamespace(single_observation_space=Box(-np.inf, np.inf, (D,)), single_action_space=Box(-1, 1, (A,)),
                        spec=SimpleNamespace(id=env_id))
    return SimpleNamespace(unwrapped=u)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    d = tmp_path_factory.mktemp("bc")
    write_demos(d / "demos" / "toy_expert.h5")
    out = d / "bc.pt"
    summary = bc_mlp.train(bc_mlp.TrainConfig(task="toy", demos=(d / "demos",), out=out, steps=400, batch_size=64,
                                              hidden=(64,), lr=3e-3, log_every=10_000, val_fraction=0.25),
                           log=lambda *_: None)
    return out, summary


def test_train_fits_the_demos_and_stores_the_normaliser(trained):
    out, summary = trained
    assert summary["trajectories"] == {"train": 3, "val": 1} and summary["pairs"] == 120
    assert summary["train_loss"] < 0.02 and summary["val_loss"] < 0.05     # normalised targets span [-1, 1]
    ck = torch.load(out, weights_only=True)
    assert ck["format"] == bc_mlp.FORMAT and ck["policy"] == "bc-mlp" and ck["env_id"] == "srdp_bench.tasks:Toy-v1"
    with h5py.File(out.parent / "demos" / "toy_expert.h5") as f:
        obs = np.concatenate([f[f"traj_{j}"]["obs"][:-1] for j in range(3)])
        act = np.concatenate([f[f"traj_{j}"]["actions"][:] for j in range(3)])
    np.testing.assert_allclose(ck["normalizer"]["obs_min"], obs.min(0), rtol=1e-6)
    np.testing.assert_allclose(ck["normalizer"]["action_max"], act.max(0), rtol=1e-6)
    assert ck["meta"]["data"][0]["sha256"] and ck["meta"]["summary"]["train_s"] >= 0


def test_policy_acts_batched_within_the_demonstrated_range(trained):
    out, _ = trained
    pol = make_policy("bc-mlp", fake_env(6, 4), "toy", out)
    assert pol.checkpoint_path == out
    ck = torch.load(out, weights_only=True)
    obs = torch.rand(3, 6) * 4 - 2
    pol.reset(0)
    a = pol.act(obs)
    assert a.shape == (3, 4) and torch.isfinite(a).all()
    assert (a >= ck["normalizer"]["action_min"] - 1e-5).all() and (a <= ck["normalizer"]["action_max"] + 1e-5).all()
    pol.reset(0)
    torch.testing.assert_close(pol.act(obs), a)          # deterministic, history cleared by reset
    pol.reset(1)
    assert pol.act(obs[0]).shape == (1, 4)             # unbatched observation


def test_missing_corrupt_and_foreign_checkpoints_raise_policy_load_error_naming_the_file(tmp_path, trained):
    env = fake_env(6, 4)
    missing = tmp_path / "nope.pt"
    with pytest.raises(PolicyLoadError, match=f"checkpoint {missing} does not exist"):
        make_policy("bc-mlp", env, "toy", missing)
    with pytest.raises(PolicyLoadError,
                       match=r"no shipped bc-mlp checkpoint for task 'nosuchtask': looked for .*bc-mlp_nosuchtask\.pt"):
        make_policy("bc-mlp", env, "nosuchtask", None)
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"\x80\x02 this is not a checkpoint")
    with pytest.raises(PolicyLoadError, match=f"checkpoint {corrupt} cannot be read"):
        make_policy("bc-mlp", env, "toy", corrupt)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(trained[0].read_bytes()[:1000])
    with pytest.raises(PolicyLoadError, match=f"checkpoint {truncated} cannot be read"):
        make_policy("bc-mlp", env, "toy", truncated)
    foreign = tmp_path / "foreign.pt"
    torch.save({"format": "something-else"}, foreign)
    with pytest.raises(PolicyLoadError, match=f"{foreign} is not a bc-mlp checkpoint"):
        make_policy("bc-mlp", env, "toy", foreign)
    with pytest.raises(PolicyLoadError, match="expects 6-d observations"):
        make_policy("bc-mlp", fake_env(7, 4), "toy", trained[0])
    with pytest.raises(PolicyLoadError, match="was trained on Toy-v1, not Other-v1"):
        make_policy("bc-mlp", fake_env(6, 4, "Other-v1"), "toy", trained[0])


def test_shipped_coating_checkpoint_is_small_and_loads_by_default():
    path = bc_mlp.default_checkpoint("coating")
    assert path.is_file() and path.stat().st_size < 1_000_000
    obs_dim = int(torch.load(path, weights_only=True)["obs_dim"])   # that it fits the real env: test_shipped_checkpoints
    pol = make_policy("bc-mlp", fake_env(obs_dim, 18, "CoatingPolishing-v1"), "coating", None)
    assert pol.checkpoint_path == path
    a = pol.act(torch.zeros(1, obs_dim))
    assert a.shape == (1, 18) and torch.isfinite(a).all()
    meta = torch.load(path, weights_only=True)["meta"]
    assert meta["command"].startswith("python -m srdp_bench.baselines.bc_mlp --task coating")
    assert meta["data"] and all(len(d["sha256"]) == 64 for d in meta["data"])


def test_training_cli_runs_as_a_module_and_registers_once(tmp_path):
    write_demos(tmp_path / "demos" / "toy_expert.h5", n=2, T=10)
    out = tmp_path / "cli.pt"
    res = subprocess.run([sys.executable, "-m", "srdp_bench.baselines.bc_mlp", "--task", "toy", "--demos",
                          str(tmp_path / "demos"), "--out", str(out), "--steps", "20", "--batch-size", "8",
                          "--hidden", "16"], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert res.returncode == 0, res.stderr
    assert out.is_file() and "wrote" in res.stdout
    assert "Warning" not in res.stderr and "already registered" not in res.stderr
    bad = subprocess.run([sys.executable, "-m", "srdp_bench.baselines.bc_mlp", "--demos", str(tmp_path / "none")],
                         capture_output=True, text=True, timeout=120, cwd=REPO)
    assert bad.returncode == 2 and "does not exist" in bad.stderr
