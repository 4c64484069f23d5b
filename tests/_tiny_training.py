"""A tiny diffusion-method training set-up shared by the method tests (fast on CPU)."""

from srdp_bench.diffusion.model import DiffusionConfig

TINY_MODEL = DiffusionConfig(down_dims=(16, 32), n_groups=4, step_embed_dim=16)


def tiny_config(config_cls, policy: str, demos, tmp_path, **kw):
    """``config_cls`` (a TrainConfig subclass) for a few steps of ``policy`` on the ``demos`` file,
    one thread, float32 export, the tiny network; ``kw`` overrides any field."""
    base = dict(policy=policy, task="coating", demos=(demos,), out=tmp_path / "run", batch_size=16, warmup_steps=2,
                num_threads=1, progress=False, lr=3e-3, ship_dtype="float32", model=TINY_MODEL,
                position_targets="world")   # synthetic demos carry no TCP poses to be relative to
    return config_cls(**{**base, **kw})


def tiny_run(cfg):
    """Train ``cfg`` for its ``steps`` from torch seed 0; returns (the Run, the per-step (loss, logs))."""
    import torch

    from srdp_bench.training import Run, get_trainer

    torch.manual_seed(0)
    run = Run(cfg, get_trainer(cfg.policy), log=lambda *_: None)
    return run, [run.train_step() for _ in range(cfg.steps)]


def env_sized_checkpoint(policy: str, config_cls, tmp_path, steps: int = 2):
    """Path of a checkpoint of ``policy`` that fits the coating env (its flat state size, 18-d actions)
    after ``steps`` steps on synthetic demos: loadable and runnable, e.g. for timing; it has
    learned nothing. The demos carry a measured-force profile (ACP's labels need one)."""
    import json

    import h5py
    import numpy as np

    from srdp_bench.dataset import write_synthetic_demos
    from srdp_bench.diffusion.checkpoint import save_checkpoint
    from srdp_bench.training import task_state_layout

    obs_dim = max(stop for _, stop in task_state_layout("coating").values())
    path = write_synthetic_demos(tmp_path / "demos" / "coating_expert.h5", lengths=(30, 34), obs_dim=obs_dim,
                                 action_dim=18, num_stages=5, pattern="smooth", seed=2)
    with h5py.File(path, "r+") as f:
        for j, key in enumerate(sorted(f)):
            a = f[key]["actions"][()]
            a[:, 15:18] = (a[:, 15:18] > 0).astype(np.float32)           # two-valued tool modes
            f[key]["actions"][...] = a
            proc = f[key]["process"][()]
            t = np.arange(len(proc))
            proc[:, 0] = np.where((t > 8) & (t < 22), 12.0 + np.sin(t + j), 0.0)
            f[key]["process"][...] = proc
    meta = json.loads(path.with_suffix(".json").read_text())
    meta["process_signals"] = {"force": "N", "b": "1", "c": "1"}
    path.with_suffix(".json").write_text(json.dumps(meta))
    run, _ = tiny_run(tiny_config(config_cls, policy, path, tmp_path / policy, steps=steps))
    return save_checkpoint(tmp_path / f"{policy}.pt", run.payload("export"))
