"""What a real cell senses, in both tasks' state observation, and the prompt entry states that
match what a successful previous stage leaves (CPU physics)."""

import gymnasium as gym
import pytest
import torch

import srdp_bench.tasks  # noqa: F401
from srdp_bench.tasks import TASK_ENV_IDS, make_expert

KW = dict(sim_backend="physx_cpu", render_backend="none")
FIRST_PROCESS = {"coating": "square_hole_polishing", "inner": "chamfer_refinement"}


@pytest.fixture(scope="module", params=sorted(TASK_ENV_IDS))
def env(request):
    e = gym.make(TASK_ENV_IDS[request.param], obs_mode="state_dict", **KW)
    e.task = request.param
    yield e
    e.close()


def _extra(env):
    u = env.unwrapped
    return u.get_obs(u.get_info())["extra"]


def _prompt_first_process_stage(env, seed):
    env.reset(seed=seed)
    u = env.unwrapped
    target = u.stage_names.index(FIRST_PROCESS[env.task])
    u.skip_to_stage(target)
    return u, u.cfg.stages[target]


def test_new_keys_are_in_the_flat_state_too(env):
    flat = gym.make(TASK_ENV_IDS[env.task], obs_mode="state", **KW)
    obs, _ = flat.reset(seed=3)
    ex = env.reset(seed=3)[0]["extra"]
    bins = env.unwrapped.cfg["observation"]["finish_bins"]
    assert ex["support_force"].shape == (1, 1)
    assert set(ex["surface_finish"]) == set(env.unwrapped.regions)
    assert all(v.shape == (1, bins) for v in ex["surface_finish"].values())
    assert obs.shape[-1] >= 1 + bins * len(env.unwrapped.regions)
    flat.close()


#: spindle running when each process stage begins in the demonstrations (the expert starts the boss
#: while the chamfer's leave time runs; every other approach runs with the spindle off)
DEMO_SPINDLE_AT_START = {"square_hole_polishing": False, "circular_hole_polishing": False,
                         "chamfer_refinement": False, "assembly_surface_polishing": True}


def test_every_prompted_process_stage_starts_with_the_pad_pressed_and_the_tool_as_demonstrated(env):
    u = env.unwrapped
    lo, hi = u.cfg.stages[u._stab_idx]["support_force"]
    stages = [st for st in u.cfg.stages if st.kind in ("polish", "chamfer")]
    assert {st.name for st in stages} <= set(DEMO_SPINDLE_AT_START)
    for st in stages:
        env.reset(seed=9401)
        u.skip_to_stage(st.index)
        ex = _extra(env)
        assert lo <= float(ex["support_force"][0, 0]) <= hi, st.name
        rpm = 1000.0 * float(ex["tool_mode"][0, 0])
        assert (rpm == pytest.approx(st["spindle_rpm"])) if DEMO_SPINDLE_AT_START[st.name] else rpm == 0.0, st.name
        assert float(ex["tool_mode"][0, 1]) < 0.01          # gripper closed on the pad
        assert bool(u.get_info()["prompted"][0, st.index])


def test_support_force_reads_the_pad_contact_and_nothing_else(env):
    env.reset(seed=9402)
    assert float(_extra(env)["support_force"][0, 0]) == 0.0      # arms up, nothing touched
    u, _ = _prompt_first_process_stage(env, 9402)
    forces = u.contacts.read()
    pad = torch.linalg.norm(sum(f for k, f in forces.items() if k.startswith("support_")), dim=-1)
    assert float(_extra(env)["support_force"][0, 0]) == pytest.approx(float(pad[0]), rel=1e-5)
    assert float(pad[0]) > 1.0


def test_the_surface_map_follows_the_worked_cells_and_never_carries_roughness(env):
    u, st = _prompt_first_process_stage(env, 9403)
    region = u.regions[st["region"]]
    before = {k: v.clone() for k, v in _extra(env)["surface_finish"].items()}
    assert all(float(v.abs().sum()) == 0.0 for v in before.values())
    expert = make_expert(u, seed=9403)
    expert.on_prompt(st.index)
    obs = None
    for _ in range(400):
        obs, *_ = env.step(expert.act(obs))
        if float(region.coverage(st["min_dwell"])[0]) > 0.15:
            break
    after = _extra(env)["surface_finish"]
    bins = u.cfg["observation"]["finish_bins"]
    worked = (region.dwell[0] >= st["min_dwell"])
    _, idx, _ = region._bins
    worked_bins = torch.zeros(bins, dtype=torch.bool).index_fill_(0, idx[worked], True)
    changed = after[st["region"]][0] != before[st["region"]][0]
    assert worked.any() and changed.any()
    assert torch.equal(changed, worked_bins)          # exactly the sectors holding a worked cell
    assert not changed.all()                          # and the others stay as they were
    for name, v in after.items():                     # the other regions were not touched
        if name != st["region"]:
            assert torch.equal(v, before[name])
    region.ra.mul_(3.0)                               # roughness is not in any observation key
    again = _extra(env)
    assert all(torch.equal(again["surface_finish"][k], after[k]) for k in after)
    assert not any("ra" in k.split("_") for k in again)


def test_a_skipped_process_stage_leaves_its_region_as_a_passed_stage_would(env):
    """The ablation's simplified workflows jump over process stages: their regions read as done in
    ``surface_finish`` (what the policy saw after that stage in every demonstration) and carry the
    passed stage's outcome; the stage skipped into is untouched."""
    u = env.unwrapped
    env.reset(seed=9404)
    last = max(st.index for st in u.cfg.stages if st.kind in ("polish", "chamfer"))
    jumped = [st for st in u.cfg.stages if st.kind in ("polish", "chamfer") and st.index < last]
    assert jumped
    fresh = _extra(env)["surface_finish"][u.cfg.stages[last]["region"]].clone()
    u.skip_to_stage(last)
    finish = _extra(env)["surface_finish"]
    for st in jumped:
        region = u.regions[st["region"]]
        assert torch.equal(finish[st["region"]], torch.ones_like(finish[st["region"]])), st.name
        assert float(region.coverage(st["min_dwell"])[0]) == 1.0
        assert torch.allclose(region.ra_points(), torch.full_like(region.ra_points(), st["target_ra"]))
        if st.kind == "chamfer":
            lo, hi = st["width_band"]
            w = region.width_points()
            assert bool(((w >= lo) & (w <= hi)).all()) and float(region.burr().max()) == 0.0
    assert torch.equal(finish[u.cfg.stages[last]["region"]], fresh)
    assert bool(u.get_info()["skipped"][0, jumped[0].index])
