"""What ships in srdp_bench/data/checkpoints: one loadable checkpoint per learned method and task,
all together inside the size budget, each recording the command-line config it was trained with."""

import pytest

import srdp_bench.diffusion.checkpoint as ck

from srdp_bench.diffusion.checkpoint import checkpoint_dir, default_checkpoint_path, load_checkpoint
import srdp_bench.baselines  # noqa: F401  (registers the built-in policies)
from srdp_bench import policies
from srdp_bench.policies import PolicyLoadError, make_policy
from srdp_bench.tasks import TASK_ENV_IDS

BUDGET_BYTES = 40 * 1000 * 1000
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
def test_every_learned_method_loads_its_shipped_checkpoint(name, task):
    path = default_checkpoint_path(SHARED.get(name, name), task)
    assert path.is_file(), f"{name} has no shipped checkpoint for {task}: {path}"
    policy = make_policy(name, None, task)
    assert policy is not None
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
