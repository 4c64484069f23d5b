"""The task tolerance study (``python -m srdp_bench.tolerance``): the noise it puts on the expert and
the table it prints."""

import pytest
import torch

from srdp_bench import tolerance
from srdp_bench.evaluation.runner import make_task_env
from srdp_bench.tasks import process_controller as pc


@pytest.fixture(scope="module")
def env():
    e = make_task_env("coating")
    yield e
    e.close()


def _run(policy, env, seed, steps):
    obs, _ = env.reset(seed=seed)
    policy.reset(seed)
    out = []
    for _ in range(steps):
        a = policy.act(obs)
        out.append(a.clone())
        obs, *_ = env.step(a)
    return out


def test_zero_sigma_is_the_unperturbed_expert(env):
    from srdp_bench.tasks import make_expert

    noisy = _run(tolerance.NoisyExpert(env, tolerance.NoiseModel(0.0)), env, 9501, 30)
    expert = make_expert(env.unwrapped, seed=0)

    class Plain:
        def reset(self, seed):
            expert.reset(seed)

        def act(self, obs):
            return expert.act(obs)

    plain = _run(Plain(), env, 9501, 30)
    assert all(torch.equal(a, b) for a, b in zip(noisy, plain))


def test_offsets_are_held_for_a_chunk_then_redrawn(env):
    policy = tolerance.NoisyExpert(env, tolerance.NoiseModel(3.0, chunk_steps=8))
    env.reset(seed=9502)
    policy.reset(9502)
    seen = []
    for _ in range(24):
        policy.act(None)
        seen.append(policy.offsets.copy())
    for start in (0, 8, 16):
        assert all((seen[start] == seen[start + k]).all() for k in range(8))
    assert not (seen[0] == seen[8]).all() and not (seen[8] == seen[16]).all()
    assert 0.2e-3 < abs(seen[0][:, :3]).mean() < 10e-3          # millimetres, as asked


def test_the_label_is_the_expert_command_without_the_offset(env):
    policy = tolerance.NoisyExpert(env, tolerance.NoiseModel(3.0))
    obs, _ = env.reset(seed=9504)
    policy.reset(9504)
    for _ in range(40):
        executed, label = policy.act_labelled(obs)
        for arm, sl in enumerate((pc.SL_P_LEFT, pc.SL_P_RIGHT)):
            offset = torch.as_tensor(policy.offsets[arm, :3], dtype=executed.dtype)
            assert torch.allclose(executed[0, sl] - label[0, sl], offset, atol=1e-6)
        assert torch.equal(executed[0, pc.I_OMEGA:pc.I_FORCE], label[0, pc.I_OMEGA:pc.I_FORCE])
        assert torch.equal(executed[0, pc.I_SPINDLE:], label[0, pc.I_SPINDLE:])
        obs, *_ = env.step(executed)


def test_noise_on_the_spindle_arm_alone_leaves_the_gripper_arm_and_keeps_the_spindle_draws(env):
    """``arms=(1,)`` (``srdp-demos --noise-arms spindle``): the gripper arm runs the expert's own
    target, the spindle arm gets exactly the offsets (and force noise) it gets with both arms noisy."""
    both = tolerance.NoisyExpert(env, tolerance.NoiseModel(3.0))
    spindle = tolerance.NoisyExpert(env, tolerance.NoiseModel(3.0, arms=(1,)))
    for p in (both, spindle):
        p.reset(9505)
        p._draw()
    assert (spindle.offsets[0] == 0).all() and (spindle.offsets[1] == both.offsets[1]).all()
    assert spindle.force_offset == both.force_offset != 0
    gripper = tolerance.NoisyExpert(env, tolerance.NoiseModel(3.0, arms=(0,)))
    gripper.reset(9505)
    gripper._draw()
    assert (gripper.offsets[1] == 0).all() and gripper.force_offset == 0 and (gripper.offsets[0] == both.offsets[0]).all()
    obs, _ = env.reset(seed=9505)
    spindle.reset(9505)
    for _ in range(16):
        executed, label = spindle.act_labelled(obs)
        assert torch.equal(executed[0, pc.SL_P_LEFT], label[0, pc.SL_P_LEFT])
        assert torch.equal(executed[0, pc.SL_R_LEFT], label[0, pc.SL_R_LEFT])
        obs, *_ = env.step(executed)
    with pytest.raises(ValueError, match="arms"):
        tolerance.NoiseModel(3.0, arms=(2,))


def test_the_same_seed_draws_the_same_noise(env):
    a = _run(tolerance.NoisyExpert(env, tolerance.NoiseModel(3.0)), env, 9503, 12)
    b = _run(tolerance.NoisyExpert(env, tolerance.NoiseModel(3.0)), env, 9503, 12)
    assert all(torch.equal(x, y) for x, y in zip(a, b))


def test_force_noise_never_switches_the_process_mode(env):
    policy = tolerance.NoisyExpert(env, tolerance.NoiseModel(50.0))
    policy.force_offset = -100.0
    a = torch.zeros(1, pc.ACTION_DIM)
    a[0, pc.I_FORCE] = 5.0
    policy.expert.act = lambda obs: a.clone()
    policy.step = 1                                    # not at a chunk start: keep the offset
    out = policy.act(None)
    assert float(out[0, pc.I_FORCE]) == pytest.approx(pc.PROCESS_MODE_MIN_FORCE)


def test_summary_counts_error_rows_as_failed_and_names_the_top_flags():
    rows = [
        {"task": "coating", "sigma_mm": 3.0, "status": "ok", "workflow": ["a", "b"],
         "stages": {"a": {"success": True, "flags": []}, "b": {"success": False, "flags": ["edge_cut"]}}},
        {"task": "coating", "sigma_mm": 3.0, "status": "error", "workflow": ["a", "b"], "stages": {}},
        {"task": "coating", "sigma_mm": 0.0, "status": "ok", "workflow": ["a", "b"],
         "stages": {"a": {"success": True, "flags": []}, "b": {"success": True, "flags": []}}},
    ]
    s = tolerance.summarize(rows)
    assert s["coating"][3.0]["a"]["ok"] == 1 and s["coating"][3.0]["a"]["n"] == 2
    text = tolerance.render(s)
    assert "| 0 | 1/1 | 1/1 |" in text
    assert "| 3 | 1/2 (error) | 0/2 (edge_cut, error) |" in text


@pytest.mark.parametrize("args, message", [
    (["--task", "nope"], "--task: unknown task 'nope'"),
    (["--seeds", "1,x"], "--seeds: expected comma-separated integers"),
    (["--seeds", ""], "--seeds"),
    (["--workers", "0"], "--workers must be >= 1"),
])
def test_bad_arguments_exit_2_with_one_line(args, message, capsys):
    assert tolerance.main(args) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err


def test_an_unreadable_data_file_is_named(tmp_path, capsys):
    bad = tmp_path / "t.toml"
    bad.write_text("version = 1\n")
    assert tolerance.main(["--file", str(bad)]) == 2
    assert str(bad) in capsys.readouterr().err
