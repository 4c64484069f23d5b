"""Scripted-expert demonstrations: ``python -m srdp_bench.demos --task coating --n N --out DIR [--seed S]``.

Writes ``DIR/<task>_expert.h5`` + ``.json`` in ManiSkill's trajectory format (``RecordEpisode``: obs,
actions, env_states, success, fail per ``traj_<k>``) and adds to every trajectory, aligned with
``obs`` (length T+1, entry 0 = the reset observation):

* ``stage`` (T+1,) int64: the true stage index (``len(stage_names)`` once the workflow is done);
* ``activity`` (T+1, S) bool: which stages' activity the robot was doing;
* ``process`` (T+1, K) float32: the process signals, columns named by the dataset's
  ``names`` attribute and ``json["process_signals"]`` (N, m/s, rpm, N, m).

The JSON also says what the actions are: ``action_layout`` names each of the 18 action values
(``index``, ``name``, ``unit``, ``frame``, ``meaning``, and the env's ``low``/``high`` bounds; see
:func:`action_layout`), ``control_freq`` the rate at which they are applied (Hz) and
``action_note`` how: the actions are process commands (TCP targets, force, feed, spindle, tool
modes) that the task's own process controller and IK execute on top of the arms'
``pd_joint_pos`` controllers, which is the ``control_mode`` the episodes report. They cannot be
converted to ManiSkill's other control modes (the env accepts ``pd_joint_pos`` only).

The JSON's ``env_info.env_id`` is module-qualified (``srdp_bench.tasks:CoatingPolishing-v1``) so
``python -m mani_skill.trajectory.replay_trajectory --traj-path DIR/<task>_expert.h5 --use-env-states``
finds the env. The ``.h5`` carries the same id and the task version as root attributes
(``env_id``, ``task_version``), so the file names its task without the JSON beside it (training
refuses a demo file whose task it cannot establish). Episode seeds are ``seed, seed+1, ...``; by
default only successful episodes are kept, until ``n`` are saved (at most ``max_attempts``
episodes). The same seed gives the same files.
Both files appear only when the run finishes (written under a temporary name, then renamed).

``--noise-mm SIGMA`` records noise-injected demonstrations (DART; Laskey et al., 2017): the expert's
targets are perturbed per chunk exactly as the tolerance study perturbs them
(:class:`~srdp_bench.tolerance.NoisyExpert`, scales from ``srdp_bench/data/tolerance.toml``), the
env runs the perturbed action, and every trajectory gains ``expert_actions`` (T, 18): the expert's
own command, its target on its path before the offset, which from the perturbed state points back
to that path. ``actions`` stays what the env ran (a replay reproduces the episode); training reads
``expert_actions`` where a trajectory has them (:class:`~srdp_bench.dataset.DemoDataset`). The
JSON records ``noise_mm``. A
policy trained on clean demonstrations never sees a state off the expert's path and so never
learns to return to it; these demonstrations show it the way back from the errors its own chunks
make.

``--policy NAME [--checkpoint PATH]`` records on-policy relabelled episodes (DAgger; Ross et al.,
2011; :mod:`srdp_bench.relabel`): the expert runs the episode, but in its process traverses the
learned policy takes over each chunk with probability ``--policy-share``; the env runs the
policy's actions there, and ``expert_actions`` holds the expert's command from every state the
policy reached, the way back to its path. Each trajectory also gains ``policy_drove`` (T,) bool.
An episode ends at its first failed stage (later states would pair the expert's plan with a
workflow that moved on), and every episode is kept. The JSON records ``relabel`` (policy, the
checkpoint's name and SHA-256, share).
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import h5py
import numpy as np
import torch
import tyro
from tqdm import tqdm

from srdp_bench.atomic_io import FolderError, check_writable_folder
from srdp_bench.policies import PolicyLoadError, UnknownPolicyError
from srdp_bench.tasks import TASK_ENV_IDS, make_expert
from srdp_bench.tasks.process_controller import (ACTION_DIM, I_FEED, I_FORCE, I_GRIP, I_OMEGA, I_SPINDLE, I_VACUUM,
                                                 SL_P_LEFT, SL_P_RIGHT, SL_R_LEFT, SL_R_RIGHT)

PROCESS_SIGNALS = ("force", "feed", "spindle_rpm", "support_force", "vibration")
PROCESS_UNITS = ("N", "m/s", "rpm", "N", "m")
ENV_MODULE = "srdp_bench.tasks"
ACTION_NOTE = ("The actions are the task's 18-D process commands (action_layout), not joint targets: the "
               "task's process controller (tasks/process_controller.py: rate limits, feed-limited tangential "
               "motion, force through the contact flange plus an admittance correction, spindle lag, tool-mode "
               "thresholds) and the env's own IK turn them into joint targets for the arms' pd_joint_pos "
               "controllers, which is the control_mode the episodes report. The env accepts no other control "
               "mode, so the demonstrations cannot be converted to ManiSkill's other control modes.")


def action_layout() -> list[dict]:
    """What each of the 18 values of the flat action is: ``index``, ``name``, ``unit``, ``frame`` and
    ``meaning``, built on the task's own index constants (``tasks/process_controller.py``)."""
    rows: dict[int, dict] = {}

    def put(sl, name, unit, frame, meaning):
        idx = range(sl.start, sl.stop) if isinstance(sl, slice) else [sl]
        for k, i in enumerate(idx):
            rows[i] = dict(index=i, name=f"{name}.{'xyz'[k]}" if isinstance(sl, slice) else name,
                           unit=unit, frame=frame, meaning=meaning)

    put(SL_P_LEFT, "p_left", "m", "world", "gripper-arm TCP position target")
    put(SL_P_RIGHT, "p_right", "m", "world", "spindle-arm TCP position target (the disc-face point)")
    put(SL_R_LEFT, "r_left", "rad", "world", "gripper-arm TCP orientation target, axis-angle of the TCP frame in world")
    put(SL_R_RIGHT, "r_right", "rad", "world", "spindle-arm TCP orientation target, axis-angle of the TCP frame in world")
    put(I_OMEGA, "omega", "rpm", "-", "spindle speed command (followed with a lag while u_spindle is on)")
    put(I_FEED, "v", "m/s", "tool tangent plane", "feed: speed limit of the disc's motion across the tool axis in "
        "process mode (spindle on and F >= 0.5 N)")
    put(I_FORCE, "F", "N", "tool axis", "normal contact force command, pressed by the contact flange in process mode")
    put(I_SPINDLE, "u_spindle", "1", "-", "spindle on when > 0")
    put(I_GRIP, "u_grip", "1", "-", "gripper closes when > 0, opens otherwise")
    put(I_VACUUM, "u_vacuum", "1", "-", "vacuum on when > 0")
    if sorted(rows) != list(range(ACTION_DIM)):
        raise RuntimeError(f"action layout covers {sorted(rows)}, the action has {ACTION_DIM} values")
    return [rows[i] for i in range(ACTION_DIM)]


#: ``--noise-arms`` -> the arms NoisyExpert perturbs (0: gripper / support arm, 1: spindle arm)
NOISE_ARMS = {"both": (0, 1), "spindle": (1,), "gripper": (0,)}


@dataclass
class DemoConfig:
    """Options of ``python -m srdp_bench.demos``."""

    task: str = "coating"
    """task name (valid: coating, inner)"""
    n: int = 10
    """number of demonstrations to save"""
    out: Path = Path("demos")
    """output directory"""
    seed: int = 0
    """first episode seed; episode k uses seed + k"""
    keep_failed: bool = False
    """also save episodes in which some stage failed"""
    max_attempts: int = 0
    """stop after this many episodes (0: 2 n)"""
    noise_mm: float = 0.0
    """noise-injected demonstrations: perturb the expert's targets by this sigma (mm) per chunk and
    record its own commands as ``expert_actions`` (0: clean demonstrations)"""
    noise_arms: str = "both"
    """which arms --noise-mm perturbs: both, spindle (the polishing arm, with the force noise) or gripper"""
    policy: str = ""
    """on-policy relabelling: this learned policy takes over the expert's process traverses, the expert's
    commands are the labels (empty: the expert drives throughout)"""
    checkpoint: Path | None = None
    """--policy's checkpoint (default: its shipped one)"""
    policy_share: float = 0.5
    """probability that --policy runs a chunk that starts in a process traverse"""

    def __post_init__(self):
        if self.task not in TASK_ENV_IDS:
            raise ValueError(f"unknown task {self.task!r}; valid: {', '.join(TASK_ENV_IDS)}")
        if self.n < 1:
            raise ValueError(f"--n must be >= 1, got {self.n}")
        if self.max_attempts < 0:
            raise ValueError(f"--max-attempts must be >= 0, got {self.max_attempts}")
        if not 0.0 <= self.noise_mm <= 20.0:
            raise ValueError(f"--noise-mm must be in [0, 20] mm, got {self.noise_mm}")
        if self.noise_arms not in NOISE_ARMS:
            raise ValueError(f"--noise-arms must be one of {', '.join(NOISE_ARMS)}, got {self.noise_arms!r}")
        if self.noise_arms != "both" and self.noise_mm == 0:
            raise ValueError("--noise-arms needs --noise-mm > 0")
        if not 0.0 < self.policy_share <= 1.0:
            raise ValueError(f"--policy-share must lie in (0, 1], got {self.policy_share}")
        if self.checkpoint is not None and not self.policy:
            raise ValueError("--checkpoint needs --policy")
        if self.policy and self.noise_mm > 0:
            raise ValueError("--policy and --noise-mm are two ways of leaving the expert's path: choose one")
        if self.policy == "expert":
            raise ValueError("--policy names the learned policy that takes over from the expert, not the expert")
        if self.checkpoint is not None and not self.checkpoint.is_file():
            raise ValueError(f"--checkpoint {self.checkpoint}: no such file")


def _labels(info: dict) -> tuple[int, np.ndarray, np.ndarray]:
    stage = int(info["stage"][0])
    activity = info["activity"][0].cpu().numpy().astype(bool)
    process = np.array([float(info[k][0]) for k in PROCESS_SIGNALS], dtype=np.float32)
    return stage, activity, process


def record(cfg: DemoConfig) -> Path:
    """Run the expert and write the demonstration files; returns the .h5 path."""
    import srdp_bench.tasks  # noqa: F401  (registers the envs)
    from mani_skill.utils.wrappers.record import RecordEpisode

    name = f"{cfg.task}_expert"
    cfg.out.mkdir(parents=True, exist_ok=True)
    tmp_name = f".partial-{name}-{os.getpid()}"
    env = gym.make(TASK_ENV_IDS[cfg.task], obs_mode="state", sim_backend="physx_cpu", render_backend="none",
                   reward_mode="sparse")
    env = RecordEpisode(env, str(cfg.out), save_trajectory=True, trajectory_name=tmp_name, save_video=False,
                        record_env_state=True, save_on_reset=False, source_type="scripted_expert",
                        source_desc=f"srdp-bench scripted expert for {cfg.task}")
    stage_names = list(env.unwrapped.stage_names)
    attempts = cfg.max_attempts or 2 * cfg.n
    noisy = _noisy_expert(env.unwrapped, cfg.noise_mm, NOISE_ARMS[cfg.noise_arms]) if cfg.noise_mm > 0 else None
    saved: list[dict] = []
    try:
        relabel, relabel_meta = _on_policy_expert(env, cfg) if cfg.policy else (None, None)
    except BaseException:
        env.close()
        raise
    bar = tqdm(total=cfg.n, desc=f"demos {cfg.task}", unit="demo")
    try:
        for k in range(attempts):
            if len(saved) >= cfg.n:
                break
            seed = cfg.seed + k
            obs, info = env.reset(seed=seed)
            if relabel is not None:
                relabel.reset(seed)
            elif noisy is None:
                expert = make_expert(env.unwrapped, seed)
            else:
                noisy.reset(seed)
            stage, act, proc, labels, drove = [], [], [], [], []
            s, a, p = _labels(info)
            stage.append(s), act.append(a), proc.append(p)
            while True:
                if relabel is not None:
                    action, label, by_policy = relabel.act_labelled(obs)
                    labels.append(label[0].cpu().numpy().astype(np.float32))
                    drove.append(by_policy)
                elif noisy is None:
                    action = expert.act(obs, info)
                else:
                    action, label = noisy.act_labelled(obs)
                    labels.append(label[0].cpu().numpy().astype(np.float32))
                obs, _, term, trunc, info = env.step(action)
                s, a, p = _labels(info)
                stage.append(s), act.append(a), proc.append(p)
                if bool(term.any()) or bool(trunc.any()):
                    break
                if relabel is not None and bool((info["stage_done"][0] & ~info["stage_success"][0]).any()):
                    break     # a failed stage: the expert's plan no longer matches the workflow
            ok = bool(info["success"][0])
            keep = ok or cfg.keep_failed or relabel is not None
            env.flush_trajectory(save=keep)
            if keep:
                saved.append(dict(seed=seed, success=ok, stage=np.array(stage, dtype=np.int64),
                                  activity=np.stack(act), process=np.stack(proc),
                                  stage_success={n: bool(info["stage_success"][0, i]) for i, n in enumerate(stage_names)},
                                  expert_actions=np.stack(labels) if labels else None,
                                  policy_drove=np.array(drove, dtype=bool) if relabel is not None else None))
                bar.update(1)
            bar.set_postfix(tried=k + 1)
    finally:
        bar.close()
        env.close()
    tmp_h5, tmp_json = cfg.out / f"{tmp_name}.h5", cfg.out / f"{tmp_name}.json"
    space = env.unwrapped.single_action_space
    layout = [dict(row, low=float(f"{lo:.7g}"), high=float(f"{hi:.7g}"))    # float32 bounds, as written in the task file
              for row, lo, hi in zip(action_layout(), space.low, space.high)]
    _add_labels(tmp_h5, tmp_json, saved, stage_names, env.unwrapped.task_spec.version,
                actions=dict(action_layout=layout, control_freq=int(env.unwrapped.task_spec.control_freq),
                             action_note=ACTION_NOTE, noise_mm=cfg.noise_mm,
                             noise_arms=cfg.noise_arms if cfg.noise_mm > 0 else None, relabel=relabel_meta))
    packed = cfg.out / f"{tmp_name}.packed.h5"
    _compressed_copy(tmp_h5, packed)
    tmp_h5.unlink()
    final_h5, final_json = cfg.out / f"{name}.h5", cfg.out / f"{name}.json"
    os.replace(packed, final_h5)
    os.replace(tmp_json, final_json)
    if len(saved) < cfg.n:
        print(f"warning: saved {len(saved)} of {cfg.n} demonstrations in {attempts} episodes", file=sys.stderr)
    return final_h5


def _noisy_expert(env, sigma_mm: float, arms: tuple[int, ...] = (0, 1)):
    """The tolerance study's noisy expert at ``sigma_mm`` on ``arms``, noise scales from its data file."""
    from srdp_bench.tolerance import DEFAULT_FILE, NoiseModel, NoisyExpert, StudyFile

    return NoisyExpert(env, NoiseModel(sigma_mm, **StudyFile.load(DEFAULT_FILE).noise, arms=arms))


def _on_policy_expert(env, cfg: DemoConfig):
    """The relabelling driver for ``--policy`` and what the JSON records of it."""
    from srdp_bench.policies import make_policy
    from srdp_bench.provenance import sha256_file
    from srdp_bench.relabel import OnPolicyExpert

    policy = make_policy(cfg.policy, env.unwrapped, cfg.task, cfg.checkpoint)
    meta = dict(policy=cfg.policy, share=cfg.policy_share, checkpoint=None, checkpoint_sha256=None)
    if cfg.checkpoint is not None:
        meta.update(checkpoint=cfg.checkpoint.name,
                    checkpoint_sha256=sha256_file(cfg.checkpoint))
    return OnPolicyExpert(env, policy, cfg.policy_share), meta


def _compressed_copy(src: Path, dst: Path) -> None:
    """Copy an HDF5 file with gzip+shuffle on every array (the per-cell task state in env_states
    changes slowly, so this shrinks a demo file several times; readers need no change)."""
    def copy(g_src, g_dst):
        for key, item in g_src.items():
            if isinstance(item, h5py.Group):
                copy(item, g_dst.create_group(key, track_order=True))
            else:
                data = item[()]
                big = getattr(data, "size", 1) >= 256
                ds = g_dst.create_dataset(key, data=data, compression="gzip" if big else None,
                                          compression_opts=4 if big else None, shuffle=big)
                ds.attrs.update(item.attrs)
        g_dst.attrs.update(g_src.attrs)

    with h5py.File(src, "r") as fs, h5py.File(dst, "w", track_order=True) as fd:
        copy(fs, fd)


def _add_labels(h5_path: Path, json_path: Path, saved: list[dict], stage_names: list[str], task_version: str,
                actions: dict | None = None) -> None:
    meta = json.loads(json_path.read_text())
    with h5py.File(h5_path, "a") as f:
        for k, (ep, row) in enumerate(zip(meta["episodes"], saved)):
            group = f[f"traj_{ep['episode_id']}"]
            n_obs = len(group["actions"]) + 1
            if len(row["stage"]) != n_obs:
                raise RuntimeError(f"label length {len(row['stage'])} != {n_obs} observations in traj_{ep['episode_id']}")
            group.create_dataset("stage", data=row["stage"])
            group.create_dataset("activity", data=row["activity"])
            ds = group.create_dataset("process", data=row["process"])
            ds.attrs["names"] = list(PROCESS_SIGNALS)
            if row.get("expert_actions") is not None:
                if row["expert_actions"].shape != group["actions"].shape:
                    raise RuntimeError(f"expert_actions {row['expert_actions'].shape} != actions "
                                       f"{group['actions'].shape} in traj_{ep['episode_id']}")
                group.create_dataset("expert_actions", data=row["expert_actions"])
            if row.get("policy_drove") is not None:
                group.create_dataset("policy_drove", data=row["policy_drove"])
            ep.update(stage_success=row["stage_success"], workflow_success=row["success"])
    env_id = meta["env_info"]["env_id"]
    if ":" not in env_id:
        meta["env_info"]["env_id"] = f"{ENV_MODULE}:{env_id}"
    with h5py.File(h5_path, "a") as f:
        f.attrs["env_id"] = meta["env_info"]["env_id"]
        f.attrs["task_version"] = task_version
    meta.update(stage_names=stage_names, process_signals=dict(zip(PROCESS_SIGNALS, PROCESS_UNITS)),
                task_version=task_version, labels_aligned_with="obs", **(actions or {}))
    json_path.write_text(json.dumps(meta, indent=2) + "\n")


def main(cfg: DemoConfig) -> int:
    try:
        check_writable_folder(cfg.out, "--out")
    except FolderError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        path = record(cfg)
    except OSError as exc:
        print(f"error: --out {cfg.out}: cannot write the demonstrations there ({exc.strerror or exc})", file=sys.stderr)
        return 2
    except (UnknownPolicyError, PolicyLoadError) as exc:
        print(f"error: --policy {cfg.policy}: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path} and {path.with_suffix('.json')}")
    return 0


def cli(argv: list[str] | None = None) -> int:
    """``python -m srdp_bench.demos`` and the ``srdp-demos`` console script."""
    torch.set_num_threads(1)
    try:
        config = tyro.cli(DemoConfig, args=argv)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return main(config)


if __name__ == "__main__":
    sys.exit(cli())
