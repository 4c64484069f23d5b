"""The shared action codec every learned method uses: position targets relative to the TCP in the
observation, 6-D rotations, tool modes; robust, clamped normalisation; old checkpoints refused."""

import pytest
import torch

from srdp_bench.diffusion.codec import ActionCodec, axis_angle_to_matrix
from srdp_bench.diffusion.normalizer import MinMaxNormalizer
from srdp_bench.policies import PolicyLoadError

OBS_DIM, LEFT, RIGHT = 60, 34, 41     # where the TCP positions sit in this fake flat observation


def _codec() -> ActionCodec:
    return ActionCodec(18, (6, 9), {15: (0.0, 1.0), 16: (-1.0, 1.0), 17: (0.0, 1.0)}, {0: LEFT, 3: RIGHT})


def _chunk(g, B=4, T=16):
    a = torch.rand(B, T, 18, generator=g) * 0.6 - 0.3
    a[..., 6:12] = (torch.rand(B, T, 6, generator=g) - 0.5) * 6.0      # rotations up to ~pi
    a[..., 15:18] = torch.tensor([1.0, -1.0, 0.0])
    obs = torch.randn(B, OBS_DIM, generator=g)
    return a, obs


def test_encode_then_decode_round_trips_positions_rotations_and_tool_modes():
    g = torch.Generator().manual_seed(0)
    codec = _codec()
    a, obs = _chunk(g)
    back = codec.decode(codec.encode(a, obs), obs)
    assert torch.allclose(back[..., :6], a[..., :6], atol=1e-6)
    assert torch.equal(back[..., 12:], a[..., 12:])
    R, R_back = axis_angle_to_matrix(a[..., 6:12].reshape(-1, 3)), axis_angle_to_matrix(back[..., 6:12].reshape(-1, 3))
    assert torch.allclose(R, R_back, atol=1e-5)


def test_positions_are_encoded_relative_to_the_reference_tcp_for_the_whole_chunk():
    g = torch.Generator().manual_seed(1)
    codec = _codec()
    a, obs = _chunk(g)
    e = codec.encode(a, obs)
    assert torch.allclose(e[..., 0:3], a[..., 0:3] - obs[:, None, LEFT:LEFT + 3])
    assert torch.allclose(e[..., 3:6], a[..., 3:6] - obs[:, None, RIGHT:RIGHT + 3])
    moved = obs.clone()
    moved[:, LEFT:LEFT + 3] += 0.1                   # the same encoded chunk from 10 cm further on
    assert torch.allclose(codec.decode(e, moved)[..., 0:3], a[..., 0:3] + 0.1, atol=1e-6)
    with pytest.raises(ValueError, match="ref_obs"):
        codec.encode(a)


def test_codec_state_round_trips_and_a_version_1_codec_is_refused():
    codec = _codec()
    again = ActionCodec.from_state_dict(codec.state_dict())
    assert again.relative == codec.relative and again.binary == codec.binary
    old = {"raw_dim": 18, "rotvec_starts": [6, 9], "binary": {"15": [0.0, 1.0]}}   # before the relative codec
    with pytest.raises(ValueError, match="version 1 .*absolute.*retrain"):
        ActionCodec.from_state_dict(old)


def test_a_checkpoint_trained_with_the_old_codec_is_refused_with_a_clear_message():
    from srdp_bench.diffusion.policy import DiffusionPolicy
    from srdp_bench.diffusion.checkpoint import make_payload
    from srdp_bench.diffusion.model import DiffusionConfig, DiffusionModel

    cfg = DiffusionConfig(down_dims=(16, 32), n_groups=4, step_embed_dim=16)
    codec = ActionCodec(18, (6, 9))
    model = DiffusionModel(cfg, (OBS_DIM,), codec.encoded_dim)
    norm = {"obs": MinMaxNormalizer(torch.zeros(OBS_DIM), torch.ones(OBS_DIM)),
            "action": MinMaxNormalizer(torch.zeros(codec.encoded_dim), torch.ones(codec.encoded_dim))}
    state = codec.state_dict()
    state.pop("version")
    state.pop("relative")                        # what a checkpoint of the absolute-target codec holds
    payload = make_payload("dp", model_config=cfg.to_dict(), obs_shape=(OBS_DIM,), action_dim=18, normalizers=norm,
                           model_state=model.state_dict(), action_codec=state, meta={})
    with pytest.raises(PolicyLoadError) as err:
        DiffusionPolicy.from_payload(payload, source="old.pt")
    msg = str(err.value)
    assert "old.pt" in msg and "codec version 1" in msg and "retrain" in msg and "\n" not in msg


def test_normaliser_excludes_outliers_and_clamps_what_lies_beyond():
    data = torch.cat([torch.linspace(0.0, 1.0, 1000), torch.tensor([50.0])]).unsqueeze(-1)
    plain = MinMaxNormalizer.fit(data)
    robust = MinMaxNormalizer.fit(data, quantile=0.005, clamp=1.5)
    assert float(plain.high) == 50.0 and float(robust.high) < 1.01       # one far target does not stretch it
    y = robust.normalize(torch.tensor([[0.5], [50.0], [-30.0]]))
    assert y[0].abs().item() < 0.05 and y[1].item() == 1.5 and y[2].item() == -1.5
    again = MinMaxNormalizer.from_state_dict(robust.state_dict())
    assert again.clamp == 1.5 and torch.equal(again.normalize(torch.tensor([[50.0]])), torch.tensor([[1.5]]))


def test_exact_dims_keep_both_demonstrated_values_of_a_rare_command():
    data = torch.zeros(1000, 2)
    data[:3, 1] = 1.0                                # a tool switched on in 0.3% of the steps
    n = MinMaxNormalizer.fit(data, quantile=0.005, exact_dims=(1,))
    assert float(n.high[1]) == 1.0
    assert float(MinMaxNormalizer.fit(data, quantile=0.005).high[1]) == 0.0


def test_the_task_publishes_where_the_tcp_positions_sit_in_the_flat_state():
    from srdp_bench.evaluation.runner import make_task_env

    env = make_task_env("coating")
    obs, _ = env.reset(seed=9601)
    layout = env.unwrapped.state_layout()
    lo, hi = layout["extra/left_tcp_pose"]
    assert torch.allclose(obs[0, lo:lo + 3], env.unwrapped.left.tcp.pose.p[0])
    lo, hi = layout["extra/right_tcp_pose"]
    assert torch.allclose(obs[0, lo:lo + 3], env.unwrapped.right.tcp_pose.p[0])
    assert max(stop for _, stop in layout.values()) == obs.shape[-1]
    env.close()


def test_training_on_demos_without_the_tasks_observation_layout_says_to_regenerate_them(tmp_path):
    from srdp_bench.dataset import write_synthetic_demos
    from srdp_bench.training import Run, TrainConfig, get_trainer

    demos = write_synthetic_demos(tmp_path / "coating_expert.h5", lengths=(8, 9), obs_dim=6, action_dim=18)
    cfg = TrainConfig(task="coating", demos=(demos,), out=tmp_path / "run", progress=False)
    with pytest.raises(ValueError, match="6 values, the coating task's state 115: regenerate the demos"):
        Run(cfg, get_trainer("dp"), log=lambda *_: None)


def test_by_default_a_tool_mode_the_demos_hold_constant_is_not_a_binary_dimension():
    """The inner task never uses the vacuum (u_vacuum is 0 throughout): training must not need a flag."""
    from types import SimpleNamespace

    from srdp_bench.training import TrainConfig, get_trainer

    actions = torch.zeros(6, 18)
    actions[:, 15] = torch.tensor([0.0, 1, 0, 1, 1, 0])
    actions[:, 16] = torch.tensor([-1.0, 0, 1, 1, -1, 0])
    demos = SimpleNamespace(actions=actions)
    trainer = get_trainer("dp")
    codec = trainer.codec(TrainConfig(task="inner", position_targets="world"), demos)
    assert codec.binary == {15: (0.0, 1.0), 16: (-1.0, 1.0)}
    with pytest.raises(ValueError, match="dimension 17 is constant"):
        trainer.codec(TrainConfig(task="inner", position_targets="world", binary_dims=(15, 16, 17)), demos)


# ---------------------------------------------------------------------- workpiece frame
POSE, VAC = 50, 20                     # where the workpiece pose and another object's position sit


def _yaw_quat(yaw: torch.Tensor) -> torch.Tensor:
    return torch.stack([torch.cos(yaw / 2), torch.zeros_like(yaw), torch.zeros_like(yaw), torch.sin(yaw / 2)], -1)


def _framed_codec():
    from srdp_bench.diffusion.codec import PlanarFrame

    frame = PlanarFrame(POSE, (LEFT, RIGHT, VAC))
    return ActionCodec(18, (6, 9), {15: (0.0, 1.0)}, frame=frame, framed=(0, 3)), frame


def _framed_chunk(g, yaw, shift):
    a, obs = _chunk(g)
    obs[:, POSE:POSE + 3] = torch.tensor(shift)
    obs[:, POSE + 3:POSE + 7] = _yaw_quat(torch.full((obs.shape[0],), yaw))
    return a, obs


def test_workpiece_frame_round_trips_positions_and_rotations():
    g = torch.Generator().manual_seed(3)
    codec, _ = _framed_codec()
    a, obs = _framed_chunk(g, 0.06, [0.01, -0.015, 0.2])
    back = codec.decode(codec.encode(a, obs), obs)
    assert torch.allclose(back[..., :6], a[..., :6], atol=1e-6)
    assert torch.equal(back[..., 12:], a[..., 12:])
    R, R_back = axis_angle_to_matrix(a[..., 6:12].reshape(-1, 3)), axis_angle_to_matrix(back[..., 6:12].reshape(-1, 3))
    assert torch.allclose(R, R_back, atol=1e-5)
    again = ActionCodec.from_state_dict(codec.state_dict())
    assert torch.allclose(again.decode(codec.encode(a, obs), obs), back)


def test_a_path_on_a_moved_workpiece_encodes_to_the_same_numbers():
    """The same target path on the workpiece, placed elsewhere and turned, is one encoded chunk, and the
    localised observation of the TCPs and objects is the same too: what the policy learns carries over
    from one randomised placement to the next."""
    from srdp_bench.diffusion.codec import _rot_z

    g = torch.Generator().manual_seed(4)
    codec, frame = _framed_codec()
    a, obs = _framed_chunk(g, 0.0, [0.0, 0.0, 0.2])
    yaw, shift = 0.05, torch.tensor([0.012, -0.009, 0.0])
    Rz = _rot_z(torch.tensor(yaw))
    moved_a, moved_obs = a.clone(), obs.clone()
    for s in (0, 3):
        moved_a[..., s:s + 3] = a[..., s:s + 3] @ Rz.T + shift
    for s in (LEFT, RIGHT, VAC):
        moved_obs[:, s:s + 3] = obs[:, s:s + 3] @ Rz.T + shift
    moved_obs[:, POSE:POSE + 3] += shift
    moved_obs[:, POSE + 3:POSE + 7] = _yaw_quat(torch.full((obs.shape[0],), yaw))
    for s in (6, 9):
        R = axis_angle_to_matrix(a[..., s:s + 3])
        from srdp_bench.diffusion.codec import matrix_to_axis_angle
        moved_a[..., s:s + 3] = matrix_to_axis_angle(Rz @ R)
    assert torch.allclose(codec.encode(moved_a, moved_obs), codec.encode(a, obs), atol=1e-5)
    local, moved_local = frame.localize_obs(obs), frame.localize_obs(moved_obs)
    for s in (LEFT, RIGHT, VAC):
        assert torch.allclose(moved_local[:, s:s + 3], local[:, s:s + 3], atol=1e-6)
    assert not torch.allclose(moved_obs[:, LEFT:LEFT + 3], obs[:, LEFT:LEFT + 3])


def test_the_frame_ignores_the_workpiece_height_so_a_pressed_mount_does_not_move_the_targets():
    g = torch.Generator().manual_seed(5)
    codec, _ = _framed_codec()
    a, obs = _framed_chunk(g, 0.03, [0.0, 0.01, 0.2])
    sunk = obs.clone()
    sunk[:, POSE + 2] -= 0.004                       # the cabin 4 mm down on its compliant mount
    assert torch.equal(codec.encode(a, sunk), codec.encode(a, obs))


@pytest.mark.parametrize("shape", [(1, 8), (1, 2), (5,), (4, 8), (300,)])
def test_localising_every_triplet_at_once_gives_the_bits_of_each_triplet_on_its_own(shape):
    """localize_obs reads the frame once for all triplets; each triplet must come out exactly as
    to_local gives it alone (the policies' observations, and so every recorded episode, rest on it)."""
    g = torch.Generator().manual_seed(11)
    _, frame = _framed_codec()
    obs = torch.randn(*shape, 60, generator=g) * 0.3
    obs[..., POSE + 3:POSE + 7] = _yaw_quat(0.2 * torch.randn(*shape, generator=g))
    want = obs.clone()
    for s in (LEFT, RIGHT, VAC):
        want[..., s:s + 3] = frame.to_local(obs[..., s:s + 3], obs)
    assert torch.equal(frame.localize_obs(obs), want)


def test_an_observation_normaliser_with_a_frame_localises_before_scaling_and_saves_it():
    g = torch.Generator().manual_seed(6)
    _, frame = _framed_codec()
    _, obs = _framed_chunk(g, 0.04, [0.02, 0.0, 0.2])
    n = MinMaxNormalizer.fit(obs, frame=frame, clamp=1.5)
    plain = MinMaxNormalizer.fit(frame.localize_obs(obs), clamp=1.5)
    assert torch.equal(n.normalize(obs), plain.normalize(frame.localize_obs(obs)))
    again = MinMaxNormalizer.from_state_dict(n.state_dict())
    assert again.frame.state_dict() == frame.state_dict() and torch.equal(again.normalize(obs), n.normalize(obs))


def test_the_trainer_builds_the_workpiece_frame_from_what_each_task_publishes():
    from types import SimpleNamespace

    from srdp_bench.training import TrainConfig, get_trainer, task_state_facts

    for task, key in (("coating", "extra/cabin_pose"), ("inner", "extra/section_pose")):
        layout, workpiece = task_state_facts(task)
        assert workpiece == key
        demos = SimpleNamespace(actions=torch.zeros(4, 18), obs_dim=max(stop for _, stop in layout.values()))
        demos.actions[:2, 15] = 1.0
        codec = get_trainer("dp").codec(TrainConfig(task=task, position_targets="workpiece", binary_dims=(15,)), demos)
        assert codec.frame.pose_index == layout[key][0] and codec.framed == (0, 3) and not codec.relative
        points = {layout[k][0] for k in ("extra/left_tcp_pose", "extra/right_tcp_pose")}
        assert points < set(codec.frame.obs_points) and layout[key][0] not in codec.frame.obs_points
        assert not codec.height_relative
        hybrid = get_trainer("dp").codec(TrainConfig(task=task, position_targets="workpiece-tcp-z", binary_dims=(15,)),
                                         demos)
        assert hybrid.framed == (0, 3) and hybrid.height_relative == {
            0: layout["extra/left_tcp_pose"][0], 3: layout["extra/right_tcp_pose"][0]}


def test_heights_relative_to_the_tcp_round_trip_and_follow_the_tool_not_the_world():
    """``workpiece-tcp-z``: horizontal targets in the workpiece frame, heights as offsets from the arm's
    TCP; the same press ("3 mm below the tool") is one encoded number at any tool height."""
    from srdp_bench.diffusion.codec import PlanarFrame

    g = torch.Generator().manual_seed(7)
    frame = PlanarFrame(POSE, (LEFT, RIGHT, VAC))
    codec = ActionCodec(18, (6, 9), {15: (0.0, 1.0)}, frame=frame, framed=(0, 3), height_relative={0: LEFT, 3: RIGHT})
    a, obs = _framed_chunk(g, 0.05, [0.01, 0.02, 0.2])
    enc = codec.encode(a, obs)
    back = codec.decode(enc, obs)
    assert torch.allclose(back[..., :6], a[..., :6], atol=1e-6) and torch.equal(back[..., 12:], a[..., 12:])
    assert torch.allclose(enc[..., 2], a[..., 2] - obs[:, None, LEFT + 2], atol=1e-6)
    assert torch.allclose(enc[..., 5], a[..., 5] - obs[:, None, RIGHT + 2], atol=1e-6)
    plain, _ = _framed_codec()
    assert torch.allclose(enc[..., :2], plain.encode(a, obs)[..., :2], atol=1e-6)
    lower_a, lower_obs = a.clone(), obs.clone()
    lower_a[..., 2] -= 0.05
    lower_obs[:, LEFT + 2] -= 0.05                     # the tool and its target 5 cm lower
    assert torch.allclose(codec.encode(lower_a, lower_obs), enc, atol=1e-6)
    again = ActionCodec.from_state_dict(codec.state_dict())
    assert again.height_relative == {0: LEFT, 3: RIGHT} and torch.allclose(again.decode(enc, obs), back)
    with pytest.raises(ValueError, match="not a framed triplet"):
        ActionCodec(18, (6, 9), frame=frame, framed=(0,), height_relative={3: RIGHT})


def test_companded_offsets_round_trip_and_keep_millimetres_near_the_tool():
    """``--compand-mm``: an arm-relative offset d is s*asinh(d/s): the offset itself near the tool, so
    the few-mm offsets of a polishing path keep their resolution, while a 0.3 m approach move is
    compressed; decoding inverts it exactly, and the scale is saved with the codec."""
    g = torch.Generator().manual_seed(11)
    s = 0.005
    codec = ActionCodec(18, (6, 9), {15: (0.0, 1.0), 16: (-1.0, 1.0), 17: (0.0, 1.0)}, {0: LEFT, 3: RIGHT},
                        compand={0: s, 3: s})
    a, obs = _chunk(g)
    enc = codec.encode(a, obs)
    back = codec.decode(enc, obs)
    assert torch.allclose(back[..., :6], a[..., :6], atol=1e-6) and torch.equal(back[..., 12:], a[..., 12:])
    d = a[..., 3:6] - obs[:, None, RIGHT:RIGHT + 3]
    assert torch.allclose(enc[..., 3:6], s * torch.asinh(d / s), atol=1e-7)
    near, far = torch.zeros(1, 18), torch.zeros(1, 18)
    near[0, 3], far[0, 3] = 0.001, 0.3                   # 1 mm and 0.3 m from the right TCP (obs zero)
    ref = torch.zeros(1, OBS_DIM)
    assert abs(float(codec.encode(near, ref)[0, 3]) - 0.001) < 2e-5      # ~ the offset itself
    assert float(codec.encode(far, ref)[0, 3]) < 0.03                       # 0.3 m -> under 3 cm of code
    again = ActionCodec.from_state_dict(codec.state_dict())
    assert again.compand == {0: s, 3: s} and torch.allclose(again.decode(enc, obs), back)
    assert ActionCodec.from_state_dict({k: v for k, v in _codec().state_dict().items() if k != "compand"}).compand == {}
    with pytest.raises(ValueError, match="neither relative nor height-relative"):
        ActionCodec(18, (6, 9), relative={0: LEFT}, compand={3: s})
    with pytest.raises(ValueError, match="positive length"):
        ActionCodec(18, (6, 9), relative={0: LEFT}, compand={0: 0.0})


def test_a_companded_height_leaves_the_horizontal_workpiece_targets_linear():
    from srdp_bench.diffusion.codec import PlanarFrame

    g = torch.Generator().manual_seed(12)
    frame = PlanarFrame(POSE, (LEFT, RIGHT, VAC))
    hyb = dict(frame=frame, framed=(0, 3), height_relative={0: LEFT, 3: RIGHT})
    codec = ActionCodec(18, (6, 9), {15: (0.0, 1.0)}, **hyb, compand={0: 0.005, 3: 0.005})
    linear = ActionCodec(18, (6, 9), {15: (0.0, 1.0)}, **hyb)
    a, obs = _framed_chunk(g, 0.05, [0.01, 0.02, 0.2])
    enc, lin = codec.encode(a, obs), linear.encode(a, obs)
    assert torch.allclose(enc[..., [0, 1, 3, 4]], lin[..., [0, 1, 3, 4]], atol=1e-7)
    assert torch.allclose(enc[..., [2, 5]], 0.005 * torch.asinh(lin[..., [2, 5]] / 0.005), atol=1e-7)
    assert torch.allclose(codec.decode(enc, obs)[..., :6], a[..., :6], atol=1e-6)


def test_the_trainer_compands_the_relative_targets_only_where_they_are_relative():
    from types import SimpleNamespace

    from srdp_bench.training import TrainConfig, get_trainer, task_state_facts

    layout, _ = task_state_facts("coating")
    demos = SimpleNamespace(actions=torch.zeros(4, 18), obs_dim=max(stop for _, stop in layout.values()))
    demos.actions[:2, 15] = 1.0
    for targets in ("tcp", "workpiece-tcp-z"):
        codec = get_trainer("dp").codec(TrainConfig(position_targets=targets, compand_mm=5.0, binary_dims=(15,)), demos)
        assert codec.compand == {0: 0.005, 3: 0.005}
    assert get_trainer("dp").codec(TrainConfig(binary_dims=(15,)), demos).compand == {}
    for bad, match in ((dict(position_targets="world", compand_mm=5.0), "needs --position-targets"),
                       (dict(position_targets="workpiece", compand_mm=5.0), "needs --position-targets"),
                       (dict(compand_mm=-1.0), "--compand-mm")):
        with pytest.raises(ValueError, match=match):
            TrainConfig(**bad)
