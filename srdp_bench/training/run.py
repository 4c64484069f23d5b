"""The shared training loop (:class:`Run`, :func:`train`): data, optimisation, logging, checkpoints,
resume and periodic evaluation (see :mod:`srdp_bench.training`).

One module, over 400 lines, because it is the one training loop: data, optimisation, logging,
checkpoints and resume share the state of :class:`Run`, and bit-identical resume depends on their
order.
"""


from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import platform
import time
import warnings
from pathlib import Path
from typing import Any, Callable

import torch
from torch import nn

from srdp_bench import MissingExtraError
from srdp_bench.provenance import sha256_file, shareable_path
from srdp_bench.diffusion.codec import ActionCodec
from srdp_bench.atomic_io import atomic_write_bytes, atomic_write_text, check_writable_folder
from srdp_bench.diffusion.checkpoint import (cast_state_dict, load_checkpoint, make_payload,
                                             save_checkpoint)
from srdp_bench.diffusion.ema import EMA
from srdp_bench.diffusion.normalizer import MinMaxNormalizer
from srdp_bench.diffusion.policy import bare_env_id
from srdp_bench.policies import PolicyLoadError

# Fields that may differ between a run and its --resume (they do not change the result).
from .config import (CODEC_FIELDS, RESUME_FREE_FIELDS, SHIP_DTYPES, TrainConfig)
from .methods import (MethodTrainer, epoch_permutation, get_trainer, lr_lambda, step_name)


def protocol_version(name: str = "paper") -> str | None:
    """Version of the evaluation protocol file (``srdp_bench.evaluation``), ``None`` without the harness."""
    try:
        from srdp_bench.evaluation.protocol import load_protocol
        return str(load_protocol(name).version)
    except Exception:
        return None


def current_task_version(task: str) -> str | None:
    try:
        from srdp_bench.tasks.task_config import load_task_config
        return load_task_config(task).version
    except Exception:
        return None


def _versions() -> dict[str, str | None]:
    from importlib.metadata import PackageNotFoundError, version
    out = {}
    for pkg in ("srdp-bench", "torch", "mani-skill", "sapien", "numpy"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = None
    return out


def _config_diff(a: dict, b: dict, skip=RESUME_FREE_FIELDS, added: dict | None = None) -> list[str]:
    """What differs between saved config ``a`` and ``b``; ``added``: fields newer than a run, whose
    absence from ``a`` means their default (name -> default)."""
    a = {**(added or {}), **a}
    keys = sorted((set(a) | set(b)) - set(skip))
    return [f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in keys if a.get(k) != b.get(k)]


def _scalar_defaults(cfg) -> dict:
    """name -> default of ``cfg``'s scalar dataclass fields (what a run saved before a field existed had)."""
    return {f.name: list(f.default) if isinstance(f.default, tuple) else f.default for f in dataclasses.fields(cfg)
            if isinstance(f.default, (int, float, str, bool, tuple)) or f.default is None}


# ---------------------------------------------------------------------- the run
class Run:
    """State of one training run (model, EMA, optimizer, data, counters); see :func:`train`."""

    def __init__(self, cfg: TrainConfig, trainer: MethodTrainer | None = None, log: Callable[[str], None] = print):
        self.cfg, self.log = cfg, log
        self.trainer = trainer or get_trainer(cfg.policy)
        torch.set_num_threads(cfg.num_threads)
        self.device = torch.device(cfg.device)
        self.ds = self.trainer.dataset(cfg)
        if len(self.ds) < 1:
            raise ValueError("the dataset has no windows")
        self._check_data()
        init = self._init_payload() if cfg.init_from is not None else None
        if init is None:
            self.codec = self.trainer.codec(cfg, self.ds)
            self.normalizers = self.trainer.fit_normalizers(cfg, self.ds, self.codec)
        else:
            self.codec = ActionCodec.from_state_dict(init["action_codec"])
            self.normalizers = {k: MinMaxNormalizer.from_state_dict(v) for k, v in init["normalizer"].items()}
        torch.manual_seed(cfg.seed)
        self.obs_shape = (self.ds.obs_dim,)
        self.model = self.trainer.build_model(cfg, self.obs_shape, self.codec.encoded_dim)
        if init is not None:
            self.model.load_state_dict(cast_state_dict(init["model"], torch.float32))
        self.model = self.model.to(self.device)
        self.ema = EMA(self.model, power=cfg.ema_power, max_decay=cfg.ema_max_decay)
        self.opt = torch.optim.AdamW(self.model.parameters(), lr=cfg.lr, betas=tuple(cfg.adam_betas),
                                     weight_decay=cfg.weight_decay)
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, lr_lambda(cfg.warmup_steps, cfg.steps))
        self.gen = torch.Generator(device=self.device).manual_seed(cfg.seed)
        self.step = 0
        self.epoch = 0
        self.batch_in_epoch = 0
        self.train_s = 0.0  # time in optimisation steps only (throughput)
        self.wall_before = 0.0  # wall time of earlier sessions (resume)
        self.steps_per_epoch = max(1, len(self.ds) // cfg.batch_size)
        self.loss_avg: float | None = None
        self.eval_history: list[dict] = []
        self._env = None

    # -------------------------------------------------------------- data checks
    def _check_data(self) -> None:
        """Every demo file must name its env (h5 attribute or JSON sidecar), and it must be --task's."""
        meta = self.ds.meta
        want = self.cfg.env_id
        for f in self.ds.files:
            if f.env_id is None:
                raise ValueError(f"demo file {f.path}: cannot establish its task (no env_id attribute in the h5 and "
                                 f"no {f.path.with_suffix('.json').name} beside it); record it with "
                                 f"python -m srdp_bench.demos, or put its JSON sidecar back")
            if bare_env_id(f.env_id) != want:
                raise ValueError(f"demo file {f.path} was recorded on {f.env_id}, but --task {self.cfg.task} "
                                 f"is {want}")
        now = current_task_version(self.cfg.task)
        if meta["task_version"] and now and meta["task_version"] != now and not meta["task_version"].startswith("synthetic"):
            warnings.warn(f"demos were recorded with task version {meta['task_version']}, the task file is now {now}")

    def _init_payload(self) -> dict[str, Any]:
        """The --init-from checkpoint, refused unless it is this run's policy, task, model and codec."""
        path, cfg = self.cfg.init_from, self.cfg
        try:
            p = load_checkpoint(path, policy=cfg.policy, kind="export")
        except PolicyLoadError as exc:
            raise ValueError(f"--init-from: {exc}") from exc
        saved = p["meta"].get("train_config") or {}
        mine = cfg.to_dict()
        # a field the checkpoint's run did not have (or binary dims left to the data) takes its value
        diff = [f"--{k.replace('_', '-')}: {saved[k]!r} there, {mine[k]!r} here" for k in CODEC_FIELDS
                if k in saved and mine[k] is not None and saved[k] != mine[k]]
        if p["model_config"] != cfg.model.to_dict():
            diff.append("the model config")
        method, method_here = dict(p.get("method_config") or {}), self.trainer.method_config(cfg)
        diff += [f"{k}: {method[k]!r} there, {method_here.get(k)!r} here" for k in method if method[k] != method_here.get(k)]
        if p["meta"].get("task") not in (None, cfg.task):
            diff.append(f"task: {p['meta']['task']!r} there, {cfg.task!r} here")
        if tuple(p["obs_shape"]) != (self.ds.obs_dim,) or int(p["action_dim"]) != self.ds.action_dim:
            diff.append(f"observation/action sizes {tuple(p['obs_shape'])}/{p['action_dim']}, the demos' "
                        f"({self.ds.obs_dim},)/{self.ds.action_dim}")
        if diff:
            raise ValueError(f"--init-from {path}: the checkpoint does not fit this run ({'; '.join(diff)})")
        self.init_record = dict(name=path.name, sha256=sha256_file(path), step=p["meta"].get("step"))
        return p

    # -------------------------------------------------------------- checkpoints
    def _meta(self) -> dict[str, Any]:
        m = self.ds.meta
        config = self.cfg.to_dict()  # a checkpoint is shared: no path of this machine goes into it
        config.update(out=shareable_path(config["out"]), export=shareable_path(config["export"]),
                      init_from=shareable_path(config["init_from"]), demos=[shareable_path(p) for p in config["demos"]])
        data = self.ds.data_record()
        data["files"] = [{**f, "path": shareable_path(f["path"])} for f in data["files"]]
        return dict(env_id=m["env_id"] or self.cfg.env_id, task=self.cfg.task,
                    task_version=m["task_version"] or current_task_version(self.cfg.task),
                    protocol_version=protocol_version(), stage_names=m["stage_names"],
                    data=data, train_config=config, step=self.step,
                    epoch=self.step / self.steps_per_epoch, steps_per_epoch=self.steps_per_epoch,
                    train_s=round(self.train_s, 3), wall_s=round(self.wall_s, 3),
                    samples_per_s=self.samples_per_s, loss_ema=self.loss_avg,
                    num_parameters=sum(p.numel() for p in self.model.parameters()),
                    init_from=getattr(self, "init_record", None),
                    versions=_versions(), python=platform.python_version(),
                    created_utc=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))

    def payload(self, kind: str = "export") -> dict[str, Any]:
        dtype = SHIP_DTYPES[self.cfg.ship_dtype] if kind == "export" else torch.float32
        train_state = None
        if kind == "train":
            train_state = dict(
                model=cast_state_dict(self.model.state_dict(), torch.float32), ema=self.ema.state_dict(),
                optimizer=self.opt.state_dict(), lr_scheduler=self.sched.state_dict(),
                generator=self.gen.get_state(), torch_rng=torch.get_rng_state(), step=self.step,
                epoch=self.epoch, batch_in_epoch=self.batch_in_epoch, train_s=self.train_s, wall_s=self.wall_s,
                loss_avg=self.loss_avg, eval_history=self.eval_history)
        return make_payload(self.cfg.policy, kind=kind, model_config=self.cfg.model.to_dict(),
                            method_config=self.trainer.method_config(self.cfg),
                            extra_cond_dim=self.trainer.extra_cond_dim(self.cfg), obs_shape=self.obs_shape,
                            action_dim=self.ds.action_dim, action_codec=self.codec.state_dict(),
                            normalizers=self.normalizers,
                            model_state=self.ema.averaged.state_dict(), meta=self._meta(), dtype=dtype,
                            train_state=train_state)

    def save_last(self) -> Path:
        return save_checkpoint(self.cfg.out_dir / "last.pt", self.payload("train"))

    def restore(self, path: Path) -> None:
        payload = load_checkpoint(path, policy=self.cfg.policy, kind="train")
        diff = _config_diff(payload["meta"]["train_config"], self.cfg.to_dict(), added=_scalar_defaults(self.cfg))
        if diff:
            raise ValueError(f"cannot resume {path}: the config differs ({'; '.join(diff)})")
        if payload["meta"]["data"]["sha256"] != self.ds.data_record()["sha256"]:
            raise ValueError(f"cannot resume {path}: the demo files differ from the ones it was trained on")
        st = payload["train_state"]
        self.model.load_state_dict(st["model"])
        self.ema.load_state_dict(st["ema"])
        self.opt.load_state_dict(st["optimizer"])
        self.sched.load_state_dict(st["lr_scheduler"])
        self.gen.set_state(st["generator"])
        torch.set_rng_state(st["torch_rng"])
        self.step, self.epoch, self.batch_in_epoch = int(st["step"]), int(st["epoch"]), int(st["batch_in_epoch"])
        self.train_s, self.wall_before = float(st["train_s"]), float(st["wall_s"])
        self.loss_avg, self.eval_history = st["loss_avg"], list(st["eval_history"])

    # -------------------------------------------------------------- metrics
    @property
    def samples_per_s(self) -> float | None:
        done = self.step * self.cfg.batch_size
        return round(done / self.train_s, 2) if self.train_s > 0 else None

    @property
    def wall_s(self) -> float:
        return self.wall_before + (time.perf_counter() - self._t0 if hasattr(self, "_t0") else 0.0)

    # -------------------------------------------------------------- one step
    def next_indices(self) -> torch.Tensor:
        if self.batch_in_epoch >= self.steps_per_epoch:
            self.epoch += 1
            self.batch_in_epoch = 0
        perm = self._perm_for(self.epoch)
        bs = self.cfg.batch_size
        idx = perm[self.batch_in_epoch * bs:(self.batch_in_epoch + 1) * bs]
        self.batch_in_epoch += 1
        return idx

    def _perm_for(self, epoch: int) -> torch.Tensor:
        if getattr(self, "_perm_epoch", None) != epoch:
            self._perm, self._perm_epoch = epoch_permutation(len(self.ds), self.cfg.seed, epoch), epoch
        return self._perm

    def prepare(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        out = {k: v.to(self.device) for k, v in batch.items()}
        out["action"] = self.normalizers["action"].normalize(self.codec.encode(out["action"], out["obs"][:, -1]))
        out["obs"] = self.normalizers["obs"].normalize(out["obs"])
        if "obs_long" in out:
            out["obs_long"] = self.normalizers["obs"].normalize(out["obs_long"])
        return out

    def train_step(self) -> tuple[float, dict[str, float]]:
        t0 = time.perf_counter()
        self.model.train()
        batch = self.prepare(self.ds.get_batch(self.next_indices()))
        loss, logs = self.trainer.loss(self.model, batch, self.gen)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"non-finite loss {loss.item()} at step {self.step}")
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        if self.cfg.grad_clip > 0:
            nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip)
        self.opt.step()
        self.sched.step()
        self.ema.update(self.model)
        self.step += 1
        self.train_s += time.perf_counter() - t0
        v = float(loss.detach())
        self.loss_avg = v if self.loss_avg is None else 0.98 * self.loss_avg + 0.02 * v
        return v, logs

    # -------------------------------------------------------------- evaluation
    def evaluate(self) -> dict[str, Any]:
        """EMA policy through the harness on ``eval_episodes`` seeds; returns scalars (also logged)."""
        from srdp_bench.evaluation.runner import evaluate_policy  # the harness, imported only here

        if self._env is None:
            from srdp_bench.evaluation.runner import make_task_env
            self._env = make_task_env(self.cfg.task)
        policy = self.trainer.make_policy(self.payload("export"), self._env)
        seeds = list(range(self.cfg.eval_seed, self.cfg.eval_seed + self.cfg.eval_episodes))
        t0 = time.perf_counter()
        rows = evaluate_policy(policy, self.cfg.task, seeds, env=self._env, prompting=True, progress=False,
                               policy_name=self.cfg.policy)
        scalars = eval_scalars(rows)
        scalars["wall_s"] = round(time.perf_counter() - t0, 2)
        # the harness's rows (stages, failure flags, process signals) stay with the run, for the failure types
        atomic_write_text(self.cfg.out_dir / "eval" / f"{step_name(self.step)}.jsonl",
                          "".join(json.dumps(_jsonable(r)) + "\n" for r in rows))
        self.eval_history.append(dict(step=self.step, epoch=self.epoch + 1, seeds=seeds, scalars=scalars))
        return scalars

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None


def _jsonable(x):  # summary.json must not fail on a stray tensor or Path
    try:
        return json.loads(json.dumps(x, default=lambda o: o.item() if hasattr(o, "item") else str(o)))
    except Exception:
        return str(x)


def eval_scalars(rows: list[dict]) -> dict[str, float]:
    """Scalars to log from the harness's rows: per-stage success and transition rates, their averages,
    workflow success, and the count of episodes that ended in an error (``summarize`` does the maths)."""
    from srdp_bench.evaluation.metrics import summarize

    s = summarize(rows)
    out: dict[str, float] = {}
    for key in ("success", "transition"):
        for stage, rate in (s.get(key) or {}).items():
            if rate and rate.get("mean") is not None:
                out[f"{key}/{stage}"] = float(rate["mean"])
        avg = (s.get("average") or {}).get(key) or {}
        if avg.get("mean") is not None:
            out[f"{key}/average"] = float(avg["mean"])
    for key in ("workflow_success", "autonomous_success"):
        if (s.get(key) or {}).get("mean") is not None:
            out[key] = float(s[key]["mean"])
    out["errors"] = float(len(s.get("errors") or []))
    return out


def train(cfg: TrainConfig, trainer: MethodTrainer | None = None, log: Callable[[str], None] = print) -> dict:
    """Run (or resume) training as ``cfg`` says; returns the summary written to ``<out>/summary.json``."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as exc:  # the core install leaves tensorboard to the `train` extra
        raise MissingExtraError("training logs to tensorboard, which is not installed: "
                           "pip install 'srdp-bench[train]'") from exc
    from tqdm import tqdm

    out = cfg.out_dir
    last = out / "last.pt"
    check_writable_folder(out, "--out")
    if not cfg.resume and last.exists():
        raise FileExistsError(f"{last} exists: pass --resume to continue that run, or choose another --out")
    run = Run(cfg, trainer, log)
    if cfg.resume:
        if not last.exists():
            raise FileNotFoundError(f"--resume: no checkpoint at {last}")
        run.restore(last)
        log(f"resumed {last} at step {run.step} (epoch {run.epoch})")
    out.mkdir(parents=True, exist_ok=True)
    n_params = sum(p.numel() for p in run.model.parameters())
    log(f"{cfg.policy}/{cfg.task}: {run.ds.num_trajectories} demos, {len(run.ds)} windows, "
        f"{run.steps_per_epoch} steps/epoch, {n_params / 1e6:.2f} M parameters, {cfg.steps} steps")
    writer = SummaryWriter(log_dir=str(out / "tb"), purge_step=run.step if cfg.resume else None)
    run._t0 = time.perf_counter()
    budget_s = cfg.time_budget_min * 60.0
    stop_step = run.step + cfg.stop_after if cfg.stop_after else None
    stopped_early = False
    bar = tqdm(total=cfg.steps, initial=run.step, desc=f"train {cfg.policy}/{cfg.task}", unit="step",
               disable=not cfg.progress, dynamic_ncols=True)
    try:
        if run.step == 0:
            writer.add_text("config", "```\n" + json.dumps(cfg.to_dict(), indent=1) + "\n```", 0)
        while run.step < cfg.steps:
            loss, logs = run.train_step()
            if run.step % cfg.log_every == 0 or run.step == cfg.steps:
                writer.add_scalar("train/loss", loss, run.step)
                writer.add_scalar("train/loss_ema", run.loss_avg, run.step)
                writer.add_scalar("train/lr", run.sched.get_last_lr()[0], run.step)
                writer.add_scalar("train/epoch", run.step / run.steps_per_epoch, run.step)
                if run.samples_per_s:
                    writer.add_scalar("train/samples_per_s", run.samples_per_s, run.step)
                for k, v in logs.items():
                    writer.add_scalar(f"train/{k}", v, run.step)
                bar.set_postfix(loss=f"{run.loss_avg:.4f}", lr=f"{run.sched.get_last_lr()[0]:.2e}",
                                sps=f"{run.samples_per_s or 0:.0f}")
            bar.update(1)
            epochs_done = run.epoch + 1 if run.batch_in_epoch >= run.steps_per_epoch else None
            if cfg.eval_every_epochs and epochs_done and epochs_done % cfg.eval_every_epochs == 0:
                scalars = run.evaluate()
                for k, v in scalars.items():
                    writer.add_scalar(f"eval/{k}", v, run.step)
                log(f"eval at step {run.step} (epoch {epochs_done}): "
                    f"workflow success {scalars.get('workflow_success', float('nan')):.2f}")
            if run.step % cfg.checkpoint_every == 0 and run.step < cfg.steps:
                run.save_last()
            if cfg.keep_every and run.step % cfg.keep_every == 0:
                save_checkpoint(out / "checkpoints" / f"{step_name(run.step)}.pt", run.payload("export"))
            if stop_step is not None and run.step >= stop_step and run.step < cfg.steps:
                log(f"--stop-after {cfg.stop_after}: stopping at step {run.step} (continue with --resume)")
                stopped_early = True
                break
            if budget_s and run.wall_s - run.wall_before >= budget_s and run.step < cfg.steps:
                log(f"time budget of {cfg.time_budget_min} min reached at step {run.step}")
                stopped_early = True
                break
    finally:
        bar.close()
        writer.flush()
    run.save_last()
    final = save_checkpoint(out / "final.pt", run.payload("export"))
    sliced = stopped_early and stop_step is not None and run.step >= stop_step
    if cfg.export is not None and not sliced:
        atomic_write_bytes(cfg.export, final.read_bytes())
    summary = dict(policy=cfg.policy, task=cfg.task, step=run.step, steps=cfg.steps, stopped_early=stopped_early,
                   epochs=run.step / run.steps_per_epoch, windows=len(run.ds), trajectories=run.ds.num_trajectories,
                   num_parameters=n_params, train_s=round(run.train_s, 2), wall_s=round(run.wall_s, 2),
                   samples_per_s=run.samples_per_s, loss_ema=run.loss_avg, data_sha256=run.ds.data_record()["sha256"],
                   final=str(final), final_bytes=final.stat().st_size, last=str(out / "last.pt"),
                   export=str(cfg.export) if cfg.export and not sliced else None, evals=run.eval_history)
    atomic_write_bytes(out / "summary.json", (json.dumps(_jsonable(summary), indent=1) + "\n").encode())
    writer.add_scalar("train/wall_s", run.wall_s, run.step)
    writer.close()
    run.close()
    log(f"done: step {run.step}, {summary['epochs']:.1f} epochs, loss {run.loss_avg:.4f}, "
        f"{run.samples_per_s} samples/s, wall {run.wall_s:.0f} s; wrote {final} ({summary['final_bytes'] / 1e6:.2f} MB)"
        + (f" and {cfg.export}" if cfg.export and not sliced else ""))
    return summary
