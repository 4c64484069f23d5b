"""Policy registry and plugins: duplicates raise, unknown names list the known ones, and a pip-installed
plugin package (entry-point group ``srdp_bench.policies``) runs through the evaluation harness."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from srdp_bench import policies
from srdp_bench.policies import ENTRY_POINT_GROUP, UnknownPolicyError, available_policies, make_policy, register_policy

REPO = Path(__file__).resolve().parent.parent
PLUGIN_DIST = "srdp-bench-null-plugin-test"
PLUGIN_MODULE = "srdp_null_plugin_test"
PLUGIN_POLICY = "null-plugin-test"


def test_duplicate_registration_raises_and_re_registering_the_same_factory_does_not():
    def one(env, task, checkpoint):  # pragma: no cover - never built
        raise AssertionError

    def two(env, task, checkpoint):  # pragma: no cover
        raise AssertionError

    try:
        register_policy("test-dup-policy")(one)
        register_policy("test-dup-policy")(one)            # same object (e.g. a re-import): fine
        with pytest.raises(ValueError, match=r"policy 'test-dup-policy' is already registered \(by .*one\)"):
            register_policy("test-dup-policy")(two)
    finally:
        policies._REGISTRY.pop("test-dup-policy", None)
    available_policies()
    with pytest.raises(ValueError, match="'expert' is already registered"):
        register_policy("expert")(two)
    with pytest.raises(ValueError, match="non-empty string"):
        register_policy("")


def test_unknown_policy_lists_the_known_ones():
    with pytest.raises(UnknownPolicyError) as err:
        make_policy("no-such-policy", None, "coating")
    msg = str(err.value)
    assert msg.startswith("unknown policy 'no-such-policy'; valid: ")
    for name in ("bc-mlp", "dp", "expert"):
        assert name in msg.split("valid: ")[1].split(", ")


def _pip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pip", *args], capture_output=True, text=True, timeout=300)


@pytest.fixture
def installed_plugin(tmp_path):
    """Build and pip-install a throwaway plugin package into this interpreter; uninstall afterwards."""
    pkg = tmp_path / "plugin"
    pkg.mkdir()
    (pkg / "pyproject.toml").write_text(textwrap.dedent(f"""\
        [build-system]
        requires = ["setuptools>=61"]
        build-backend = "setuptools.build_meta"

        [project]
        name = "{PLUGIN_DIST}"
        version = "0.0.1"

        [project.entry-points."{ENTRY_POINT_GROUP}"]
        {PLUGIN_POLICY} = "{PLUGIN_MODULE}"

        [tool.setuptools]
        py-modules = ["{PLUGIN_MODULE}"]
        """))
    (pkg / f"{PLUGIN_MODULE}.py").write_text(textwrap.dedent(f'''\
        """A policy that holds every command at zero with the tools off (a plugin test)."""
        import torch

        from srdp_bench.policies import Policy, register_policy


        class NullPolicy(Policy):
            def __init__(self, env):
                self.action_dim = env.unwrapped.single_action_space.shape[-1]

            def act(self, obs):
                a = torch.zeros(obs.shape[0], self.action_dim)
                a[:, -3:] = -1.0
                return a


        @register_policy("{PLUGIN_POLICY}")
        def make_null(env, task, checkpoint):
            return NullPolicy(env)
        '''))
    _pip("uninstall", "-y", PLUGIN_DIST)          # a stale copy from a killed run
    res = _pip("install", "--no-deps", "--no-build-isolation", "--no-index", "-q", str(pkg))
    assert res.returncode == 0, res.stdout + res.stderr
    try:
        yield pkg
    finally:
        res = _pip("uninstall", "-y", PLUGIN_DIST)
        assert res.returncode == 0, res.stdout + res.stderr


def test_installed_plugin_runs_through_the_harness(installed_plugin, tmp_path):
    proto = tmp_path / "tiny.toml"        # one short episode: 20 control steps
    proto.write_text('version = "plugin-test-1"\n[protocol.paper]\ngroups = 1\ntrials = 1\n'
                     '[protocol.paper.task.coating]\nmax_episode_steps = 20\nseeds = [[1]]\n')
    out = tmp_path / "run"
    res = subprocess.run([sys.executable, "-m", "srdp_bench.eval", "--policy", PLUGIN_POLICY, "--task", "coating",
                          "--seeds", "1", "--protocol-file", str(proto), "--out", str(out), "--no-progress",
                          "--no-plots"], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    rows = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    assert len(rows) == 1
    row = rows[0]
    assert row["policy"] == PLUGIN_POLICY and row["status"] == "ok" and row["seed"] == 1
    assert row["steps"] == 20 and row["truncated"] and row["protocol_version"] == "plugin-test-1"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["policy"] == PLUGIN_POLICY and summary["average"]["success"]["mean"] == 0.0
    assert f"## coating — {PLUGIN_POLICY}" in (out / "tables.md").read_text()
