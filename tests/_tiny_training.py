"""A tiny diffusion-method training set-up shared by the method tests (fast on CPU)."""

from srdp_bench.diffusion.model import DiffusionConfig

TINY_MODEL = DiffusionConfig(down_dims=(16, 32), n_groups=4, step_embed_dim=16)


def tiny_config(config_cls, policy: str, demos, tmp_path, **kw):
    """``config_cls`` (a TrainConfig subclass) for a few steps of ``policy`` on the ``demos`` file,
    one thread, float32 export, the tiny network; ``kw`` overrides any field."""
    base = dict(policy=policy, task="coating", demos=(demos,), out=tmp_path / "run", batch_size=16, warmup_steps=2,
                num_threads=1, progress=False, lr=3e-3, ship_dtype="float32", model=TINY_MODEL)
    return config_cls(**{**base, **kw})


def tiny_run(cfg):
    """Train ``cfg`` for its ``steps`` from torch seed 0; returns (the Run, the per-step (loss, logs))."""
    import torch

    from srdp_bench.training import Run, get_trainer

    torch.manual_seed(0)
    run = Run(cfg, get_trainer(cfg.policy), log=lambda *_: None)
    return run, [run.train_step() for _ in range(cfg.steps)]
