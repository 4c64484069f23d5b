"""Test helpers for the evaluation harness: small policies (registered on import) and a scripted env.

Policies (``--plugin _eval_fakes`` with ``tests/`` on PYTHONPATH in subprocesses):
* ``test-hold``: privileged; commands the current pose references (the arms stay put), tools off.
* ``test-hold2``: the same under a second name (for --compare).
* ``test-slow``: ``test-hold`` plus a short sleep per step (for kill-and-resume).
* ``test-raise``: ``test-hold`` that raises at step 3 of every episode with an odd seed.
* ``test-ckpt``: needs a checkpoint file whose text is ``ok``; else PolicyLoadError naming it.
* ``test-shipped``: ``test-hold`` whose default checkpoint (no ``--checkpoint``) is the file
  ``$SRDP_TEST_SHIPPED`` names, as a shipped one; it records the file as ``checkpoint_path``.
* ``test-die``: ``test-hold`` whose process exits (``os._exit``, as a killed Ray actor) at step 3 of
  seed 942 the first time and of seed 943 every time; each ``reset(seed)`` appends the seed to
  ``$SRDP_TEST_DIE_DIR/runs.txt`` (the folder also holds the "died once" marker).

``ScriptedEnv`` mimics the task env's info contract without physics: each stage lasts a fixed
number of steps and ends with a scripted outcome; the transition into a stage is judged one step
after the previous stage ended, with a scripted outcome.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from srdp_bench.policies import Policy, PolicyLoadError, register_policy
from srdp_bench.tasks.task_spec import TaskSpec


class HoldPolicy(Policy):
    privileged = True

    def __init__(self, env, sleep: float = 0.0, raise_at: int | None = None):
        self.env = env.unwrapped
        self.sleep, self.raise_at = sleep, raise_at
        self.steps, self.seed, self.prompts = 0, None, []

    def reset(self, seed=None):
        self.steps, self.seed = 0, seed

    def on_prompt(self, stage):
        self.prompts.append(stage)

    def act(self, obs):
        from srdp_bench.tasks.rotations import matrix_to_axis_angle

        self.steps += 1
        if self.raise_at is not None and self.seed is not None and self.seed % 2 == 1 and self.steps == self.raise_at:
            raise RuntimeError(f"deliberate failure at step {self.steps}")
        if self.sleep:
            time.sleep(self.sleep)
        u = self.env
        a = torch.zeros(u.num_envs, 18)
        u._init_refs()
        ref, rot = u.controller.ref_pos, u.controller.ref_rot
        a[:, 0:3], a[:, 3:6] = ref[:, 0], ref[:, 1]
        a[:, 6:9] = matrix_to_axis_angle(rot[:, 0])
        a[:, 9:12] = matrix_to_axis_angle(rot[:, 1])
        a[:, 15:] = -1.0
        return a


@register_policy("test-hold")
def _hold(env, task, checkpoint):
    return HoldPolicy(env)


@register_policy("test-hold2")
def _hold2(env, task, checkpoint):
    return HoldPolicy(env)


@register_policy("test-slow")
def _slow(env, task, checkpoint):
    return HoldPolicy(env, sleep=0.03)


@register_policy("test-raise")
def _raise(env, task, checkpoint):
    return HoldPolicy(env, raise_at=3)


@register_policy("test-ckpt")
def _ckpt(env, task, checkpoint):
    if checkpoint is None:
        raise PolicyLoadError("test-ckpt needs --checkpoint")
    if not Path(checkpoint).is_file():
        raise PolicyLoadError(f"checkpoint {checkpoint} not found")
    if Path(checkpoint).read_text().strip() != "ok":
        raise PolicyLoadError(f"checkpoint {checkpoint} is corrupt (expected the text 'ok')")
    return HoldPolicy(env)


SHIPPED_VAR = "SRDP_TEST_SHIPPED"


@register_policy("test-shipped")
def _shipped(env, task, checkpoint):
    policy = HoldPolicy(env)
    policy.checkpoint_path = Path(checkpoint or os.environ[SHIPPED_VAR])
    return policy


DIE_DIR_VAR = "SRDP_TEST_DIE_DIR"
DIE_ONCE, DIE_ALWAYS = 942, 943


class DyingPolicy(HoldPolicy):
    def reset(self, seed=None):
        super().reset(seed)
        with open(Path(os.environ[DIE_DIR_VAR]) / "runs.txt", "a") as f:
            f.write(f"{seed}\n")

    def act(self, obs):
        if self.steps == 2:             # this is the 3rd act
            marker = Path(os.environ[DIE_DIR_VAR]) / f"died-{self.seed}"
            if self.seed == DIE_ALWAYS or (self.seed == DIE_ONCE and not marker.exists()):
                marker.touch()
                os._exit(1)
        return super().act(obs)


@register_policy("test-die")
def _die(env, task, checkpoint):
    return DyingPolicy(env)


# ---------------------------------------------------------------------------- scripted env
@dataclass
class FakeStage:
    index: int
    name: str
    kind: str
    time_limit: float = 10.0
    transition_limit: float = 5.0
    params: dict = field(default_factory=dict)

    def __getitem__(self, k):
        return self.params[k]


class FakeCfg:
    def __init__(self, stages):
        self.stages = tuple(stages)
        self.dt = 0.05
        self.version = "fake-1"
        self.process = {"C": 1.0, "alpha": -0.16, "beta": -0.28, "gamma": 0.33, "F_ref": 10.0, "omega_ref": 2000.0,
                        "v_ref": 0.04, "ra_unit": 1.0}

    def __getitem__(self, k):
        assert k == "process"
        return self.process


POLISH = dict(region="hole", spindle_rpm=2000.0, stage_factor=1.0, target_ra=1.0, log_tolerance=0.22,
              force_band=[4.0, 25.0], feed_band=[0.008, 0.06], force_rate=60.0, feed_rate=0.4)


class _Tracker:
    def __init__(self):
        self.stage = torch.zeros(1, dtype=torch.long)
        self.t_in_stage = torch.zeros(1)
        self.since_prev_end = torch.zeros(1)


class ScriptedEnv:
    """``outcomes[i] = (success, category_code, flags)`` of stage i; ``transitions[i]`` = reason code
    (0 ok, 1 out_of_order, 2 not_started) of the transition into stage i; ``length`` steps per stage."""

    num_envs = 1
    spec = None
    FLAGS = ("out_of_order", "not_started", "timeout", "edge_cut", "roughness_out_of_band")
    RAW = ("coverage", "mean_force")

    def __init__(self, kinds=("stabilise", "polish", "polish", "grasp"), length=4, outcomes=None, transitions=None,
                 chamfer=False, max_steps=100):
        names = [f"s{i}_{k}" for i, k in enumerate(kinds)]
        self.cfg = FakeCfg([FakeStage(i, n, k, params=dict(POLISH, region=f"r{i}") if k in ("polish", "chamfer")
                                      else {}) for i, (n, k) in enumerate(zip(names, kinds))])
        self.stage_names = tuple(names)
        self.task_spec = TaskSpec(name="fake", env_id="", version=self.cfg.version, control_freq=round(1 / self.cfg.dt),
                                  stages=self.cfg.stages, process=self.cfg.process)
        self.flag_names = self.FLAGS
        self.raw_names = self.RAW
        self.S = len(kinds)
        self.length = length
        self.outcomes = outcomes or {}
        self.transitions = transitions or {}
        self.chamfer = chamfer
        self.max_steps = max_steps
        self.single_action_space = gym.spaces.Box(np.zeros(18, np.float32), np.full(18, 1.0e4, np.float32))
        self.prompt_calls = []
        self.unwrapped = self
        self.closed = False

    # ---- state
    def _reset_state(self):
        S = self.S
        self.tracker = _Tracker()
        self.t = 0
        self.done = torch.zeros(1, S, dtype=torch.bool)
        self.success = torch.zeros(1, S, dtype=torch.bool)
        self.category = torch.zeros(1, S, dtype=torch.long)
        self.flags = torch.zeros(1, S, len(self.FLAGS), dtype=torch.bool)
        self.raw = torch.zeros(1, S, len(self.RAW))
        self.tdone = torch.zeros(1, S, dtype=torch.bool)
        self.tsucc = torch.zeros(1, S, dtype=torch.bool)
        self.treason = torch.zeros(1, S, dtype=torch.long)
        self.prompted = torch.zeros(1, S, dtype=torch.bool)
        self.in_stage = 0
        self.last_action = torch.zeros(1, 18)

    def reset(self, seed=None, options=None):
        self._reset_state()
        self.seed = seed
        info = self.get_info()
        return self.get_obs(info), info

    def skip_to_stage(self, target):
        """As the task envs' public hook: the workflow moves to ``target``, its clocks restart, and the
        stage is prompted into its entry state."""
        self.tracker.stage[:] = int(target)
        self.tracker.t_in_stage[:] = 0.0
        self.tracker.since_prev_end[:] = 0.0
        self.prompt_stage()

    def prompt_stage(self):
        cur = int(self.tracker.stage[0])
        self.prompt_calls.append(cur)
        if cur < self.S:
            self.prompted[0, cur] = True
            self.in_stage = 0

    def step(self, action):
        self.last_action = torch.as_tensor(action).reshape(1, 18)
        self.t += 1
        cur = int(self.tracker.stage[0])
        if cur < self.S:
            self.in_stage += 1
            if cur > 0 and not self.tdone[0, cur] and self.in_stage >= 1:
                reason = self.transitions.get(cur, 0)
                self.tdone[0, cur] = True
                self.tsucc[0, cur] = reason == 0
                self.treason[0, cur] = reason
            if self.in_stage >= self.length:
                ok, cat, flags = self.outcomes.get(cur, (True, 0, ()))
                self.done[0, cur] = True
                self.success[0, cur] = ok
                self.category[0, cur] = 0 if ok else cat
                for f in flags:
                    self.flags[0, cur, self.FLAGS.index(f)] = True
                self.raw[0, cur] = torch.tensor([0.9, 11.0])
                self.tracker.stage[0] = cur + 1
                self.in_stage = 0
        info = self.get_info()
        term = torch.tensor([int(self.tracker.stage[0]) >= self.S])
        trunc = torch.tensor([self.t >= self.max_steps])
        return self.get_obs(info), torch.zeros(1), term, trunc, info

    def get_info(self):
        a = self.last_action[0]
        info = dict(stage=self.tracker.stage.clone(), stage_done=self.done.clone(), stage_success=self.success.clone(),
                    stage_category=self.category.clone(), stage_flags=self.flags.clone(),
                    stage_signals=self.raw.clone(), transition_done=self.tdone.clone(),
                    transition_success=self.tsucc.clone(), transition_reason=self.treason.clone(),
                    prompted=self.prompted.clone(), activity=torch.zeros(1, self.S, dtype=torch.bool),
                    force=torch.tensor([float(a[14]) * 0.9]), feed=torch.tensor([float(a[13])]),
                    spindle_rpm=torch.tensor([float(a[12])]), action_nonfinite=torch.zeros(1),
                    action_clipped=torch.zeros(1))
        for st in self.cfg.stages:
            if st.kind in ("polish", "chamfer"):
                base = 3.0 if not self.done[0, st.index] else 1.0 + 0.01 * st.index
                info[f"ra_points_{st['region']}"] = torch.full((1, 4), base)
        if self.chamfer:
            info["chamfer_width_mm"] = torch.linspace(0.45, 0.55, 10).reshape(1, 10)
        return info

    def get_obs(self, info=None):
        return torch.zeros(1, 4)

    def close(self):
        self.closed = True


class ScriptedPolicy(Policy):
    """Returns ``actions[k]`` (18 floats) at step k of an episode (the last one repeated)."""

    def __init__(self, actions=None):
        self.actions = actions or [[0.0] * 18]
        self.k = 0
        self.prompts = []

    def reset(self, seed=None):
        self.k = 0

    def on_prompt(self, stage):
        self.prompts.append(stage)

    def act(self, obs):
        a = self.actions[min(self.k, len(self.actions) - 1)]
        self.k += 1
        return torch.tensor([a], dtype=torch.float32)
