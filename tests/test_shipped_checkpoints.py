"""What ships in srdp_bench/data/checkpoints: one loadable checkpoint per learned method and task,
all together inside the size budget, each recording the command-line config it was trained with."""

import re
from pathlib import Path

import pytest

import srdp_bench.diffusion.checkpoint as ck

from srdp_bench.diffusion.checkpoint import checkpoint_dir, default_checkpoint_path, load_checkpoint
import srdp_bench.baselines  # noqa: F401  (registers the built-in policies)
from srdp_bench import policies
from srdp_bench.policies import PolicyLoadError, make_policy
from srdp_bench.tasks import TASK_ENV_IDS

BUDGET_BYTES = 40 * 1000 * 1000
MAIN_SH = Path(__file__).resolve().parents[1] / "scripts" / "main.sh"
NO_CHECKPOINT = {"expert"}
#: registered name -> the checkpoint it loads (the SRDP ablations share SRDP's)
SHARED = {"srdp-no-stage": "srdp", "srdp-no-rough": "srdp", "srdp-no-feas": "srdp"}
#: the built-in policies (registered by srdp_bench.baselines; other tests register throwaway ones)
BUILT_IN = sorted(n for n, f in policies._REGISTRY.items() if f.__module__.startswith("srdp_bench.baselines."))
LEARNED = sorted(set(BUILT_IN) - NO_CHECKPOINT)


def test_the_built_in_methods_are_all_covered():
    assert {"dp", "srdp", "hil", "acp", "bc-mlp"} <= set(LEARNED)


def test_all_shipped_checkpoints_fit_the_budget():
    files = sorted(checkpoint_dir().glob("*.pt"))
    assert files, "no shipped checkpoints"
    total = sum(f.stat().st_size for f in files)
    assert total < BUDGET_BYTES, f"{total / 1e6:.1f} MB shipped, budget {BUDGET_BYTES / 1e6:.0f} MB"


@pytest.mark.parametrize("task", sorted(TASK_ENV_IDS))
@pytest.mark.parametrize("name", LEARNED)
def test_every_learned_method_ships_a_checkpoint_for_its_task(name, task):
    path = default_checkpoint_path(SHARED.get(name, name), task)
    assert path.is_file(), f"{name} has no shipped checkpoint for {task}: {path}"
    if name == "bc-mlp":
        return                                    # its own format (docs/adding-a-baseline.md)
    meta = load_checkpoint(path)["meta"]
    assert meta["task"] == task
    assert meta["train_config"]["task"] == task and meta["train_config"]["policy"] == SHARED.get(name, name)


@pytest.mark.parametrize("name", sorted(set(LEARNED) - {"bc-mlp"}))
def test_a_missing_shipped_checkpoint_names_the_file_and_the_train_command(name, tmp_path, monkeypatch):
    monkeypatch.setattr(ck, "checkpoint_dir", lambda: tmp_path)   # where no checkpoint is, whatever ships
    trained_as = SHARED.get(name, name)
    path = default_checkpoint_path(trained_as, "coating")
    assert path.parent == tmp_path
    with pytest.raises(PolicyLoadError) as err:
        make_policy(name, None, "coating", None)
    assert str(path) in str(err.value)
    assert f"python -m srdp_bench.train --policy {trained_as} --task coating" in str(err.value)


@pytest.fixture(scope="module")
def task_envs():
    from srdp_bench.evaluation.runner import make_task_env

    envs = {task: make_task_env(task) for task in sorted(TASK_ENV_IDS)}
    yield envs
    for e in envs.values():
        e.close()


@pytest.mark.parametrize("task", sorted(TASK_ENV_IDS))
@pytest.mark.parametrize("name", LEARNED)
def test_a_shipped_checkpoint_that_does_not_fit_the_env_is_refused_naming_the_mismatch(name, task, task_envs):
    """The task observations grew (support force, surface-finish map) and the action codec changed
    after these checkpoints were trained: until each is retrained, the harness refuses it with one
    line naming the file and the mismatch (shapes or codec); a retrained one must load."""
    env = task_envs[task]
    want = tuple(env.unwrapped.single_observation_space.shape)
    path = default_checkpoint_path(SHARED.get(name, name), task)
    try:
        make_policy(name, env, task)
    except PolicyLoadError as err:
        msg = str(err)
        assert str(path) in msg and "\n" not in msg
        assert (f"{want[-1]}" in msg and "observations" in msg) or "codec version 1" in msg, msg


def _main_job_policy() -> str:
    """The policy `scripts/main.sh` (the README's main job) evaluates from the shipped checkpoints."""
    execs = [line for line in MAIN_SH.read_text().splitlines() if line.startswith("exec ")]
    found = re.findall(r"--policy\s+([\w-]+)", "\n".join(execs))
    assert len(found) == 1, "scripts/main.sh should exec one command naming one --policy"
    return found[0]


@pytest.mark.parametrize("task", sorted(TASK_ENV_IDS))
def test_the_main_job_policy_loads_its_shipped_checkpoint_on_every_task(task, task_envs):
    """`bash scripts/main.sh` runs its policy on `--task all` from the shipped files: each must load."""
    name = _main_job_policy()
    policy = make_policy(name, task_envs[task], task)       # raises PolicyLoadError on a refused file
    assert policy is not None
