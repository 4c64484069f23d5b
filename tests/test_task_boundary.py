"""The task boundary (DEVELOPERS.md, "What tasks publish"): policies, the constraint library, the
trainer and the harness read of an env only what the task publishes.

The check parses every module outside the tasks package (``srdp_bench/`` and ``baselines/``) and
reports each attribute read on ``env.unwrapped``, or on a name (or ``self.<name>``) bound to it,
whose attribute is not in ``PUBLIC_ENV_API``. The modules in ``TASK_SIDE_TOOLS`` drive the
simulator or the scripted expert themselves and are exempt, for the reason given beside each.
"""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: what a task env publishes (PolishingTaskEnv and ManiSkill's BaseEnv public API)
PUBLIC_ENV_API = frozenset({
    "task_spec", "stage_names", "flag_names", "raw_names", "state_layout", "workpiece_pose_key",
    "skip_to_stage", "prompt_stage", "get_obs", "get_info", "single_action_space", "single_observation_space",
    "spec", "control_freq", "num_envs", "device",
})

#: tools on the task side of the boundary: they drive the simulator's process or the expert
TASK_SIDE_TOOLS = {
    "srdp_bench/calibration_passes.py": "runs the calibration passes through the env's process model",
    "srdp_bench/tolerance.py": "perturbs the scripted expert's commands inside the env",
    "srdp_bench/relabel.py": "lets the scripted expert label the states a policy drives the env into",
}


def _unwrapped(node: ast.AST) -> bool:
    """``<expr>.unwrapped`` or ``getattr(<expr>, "unwrapped", ...)``."""
    if isinstance(node, ast.Attribute) and node.attr == "unwrapped":
        return True
    return (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "getattr"
            and len(node.args) >= 2 and isinstance(node.args[1], ast.Constant) and node.args[1].value == "unwrapped")


def _key(node: ast.AST) -> str | None:
    """A name ``u`` or a ``self.u`` attribute, as a string; None for anything else."""
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "self":
        return f"self.{node.attr}"
    return None


def boundary_violations(source: str, filename: str = "<source>") -> list[str]:
    """``file:line: .attr`` for each read of an unpublished attribute of an unwrapped env in ``source``."""
    tree = ast.parse(source, filename)
    bound = set()                        # names and self.<attr> assigned an unwrapped env anywhere in the module
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and _unwrapped(node.value):
            bound.update(k for k in map(_key, node.targets) if k)
    out = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Attribute) or node.attr in PUBLIC_ENV_API:
            continue
        if _unwrapped(node.value) or _key(node.value) in bound:
            out.append((node.lineno, f"{filename}:{node.lineno}: .{node.attr}"))
    return [v for _, v in sorted(out)]


def product_modules() -> list[Path]:
    files = sorted((ROOT / "srdp_bench").rglob("*.py")) + sorted((ROOT / "baselines").rglob("*.py"))
    return [p for p in files if str(p.relative_to(ROOT)) not in TASK_SIDE_TOOLS]


def test_no_module_outside_the_tasks_reads_an_unpublished_env_attribute():
    found = [v for p in product_modules() for v in boundary_violations(p.read_text(), str(p.relative_to(ROOT)))]
    assert not found, "modules read env internals the task does not publish:\n" + "\n".join(found)


def test_the_check_catches_a_policy_that_reads_the_env_config():
    src = '''
def make(env):
    version = env.unwrapped.cfg["version"]
    u = getattr(env, "unwrapped", env)
    space = u.single_action_space
    return u.tracker.stage, space


class P:
    def __init__(self, env):
        self.env = env.unwrapped
        self.spec = self.env.task_spec
        self.limits = self.env._stage_limits
'''
    assert boundary_violations(src, "policy.py") == ["policy.py:3: .cfg", "policy.py:6: .tracker",
                                                     "policy.py:13: ._stage_limits"]


def test_the_exempt_tools_exist_and_the_tasks_publish_their_spec():
    for rel in TASK_SIDE_TOOLS:
        assert (ROOT / rel).is_file(), rel
    from srdp_bench.tasks import ACTION_LAYOUT, task_spec
    from srdp_bench.tasks.polishing_env import PolishingTaskEnv

    assert isinstance(PolishingTaskEnv.task_spec, property)
    spec = task_spec("inner")
    assert spec.stage_names[0] == "cooperative_transportation" and spec.action is ACTION_LAYOUT
    assert [s.name for s in spec.process_stages] == ["chamfer_refinement", "assembly_surface_polishing"]
