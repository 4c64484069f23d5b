"""The policy side of ``python -m srdp_bench.bench``: where latency is measured and how it is compared."""

from pathlib import Path

import pytest

from _tiny_training import env_sized_checkpoint
from srdp_bench.bench import BenchConfig, latency_ratios, latency_stage, main, policy_checkpoints
from srdp_bench.policy_bench import measure_chunk_latency, measure_train_throughput


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    """Untrained checkpoints that fit the coating env (timing does not depend on what was learned)."""
    import srdp_bench.baselines  # noqa: F401  (registers the trainers)
    from srdp_bench.baselines.acp import ACPTrainConfig
    from srdp_bench.training import TrainConfig

    tmp = tmp_path_factory.mktemp("ck")
    return {"dp": env_sized_checkpoint("dp", TrainConfig, tmp), "acp": env_sized_checkpoint("acp", ACPTrainConfig, tmp)}


def test_latency_stage_defaults_to_the_first_polishing_stage():
    assert latency_stage(BenchConfig(task="coating")) == "square_hole_polishing"
    assert latency_stage(BenchConfig(task="inner")) == "chamfer_refinement"
    assert latency_stage(BenchConfig(task="coating", latency_stage="none")) is None
    assert latency_stage(BenchConfig(task="coating", latency_stage="vacuum_cleaning")) == "vacuum_cleaning"


def test_latency_ratios_are_against_dp_measured_in_the_same_run():
    rec = {name: {"chunk_latency": {"p50_ms": ms}} for name, ms in (("dp", 20.0), ("srdp", 24.0), ("hil", 18.0))}
    assert latency_ratios(rec) == {"srdp": pytest.approx(1.2), "hil": pytest.approx(0.9)}
    assert latency_ratios({"srdp": rec["srdp"]}) == {}
    both = {f"{n}@{b}": {"chunk_latency": {"p50_ms": ms * (2 if b == "eager" else 1)}}
            for n, ms in (("dp", 10.0), ("srdp", 12.0)) for b in ("frozen", "eager")}
    assert latency_ratios(both) == {"srdp@frozen": pytest.approx(1.2), "srdp@eager": pytest.approx(1.2)}


def test_checkpoints_are_given_per_policy_and_bad_ones_are_named(capsys):
    assert policy_checkpoints(BenchConfig(policy=("dp",), checkpoint=("a.pt",))) == {"dp": Path("a.pt")}
    cfg = BenchConfig(policy=("dp", "srdp"), checkpoint=("dp=a.pt", "srdp=b.pt"))
    assert policy_checkpoints(cfg) == {"dp": Path("a.pt"), "srdp": Path("b.pt")}
    assert policy_checkpoints(BenchConfig(policy=("dp", "srdp"), checkpoint=("srdp=b.pt",))) == {"srdp": Path("b.pt")}
    for args, msg in ((["--policy", "dp", "srdp", "--checkpoint", "a.pt"], "NAME=PATH"),
                      (["--policy", "dp", "--checkpoint", "hil=a.pt", "dp=b.pt"], "'hil' is not one of --policy"),
                      (["--checkpoint", "a.pt"], "--checkpoint needs --policy"),
                      (["--policy", "dp", "--sampling", "jit"], "--sampling jit: valid backends are frozen, eager")):
        assert main(args) == 2
        assert msg in capsys.readouterr().err


def test_chunk_latency_runs_in_the_requested_stage_and_rejects_unknown_ones(checkpoints):
    out = measure_chunk_latency("dp", "coating", checkpoints["dp"], chunks=2, warmup=0, stage="circular_hole_polishing")
    assert out["stage"] == "circular_hole_polishing" and out["n"] == 2
    assert out["per_step_ms"] > 0 and out["p50_ms"] > 0
    assert out["parts"] == {}                              # DP reports no hook timings
    with pytest.raises(ValueError, match="valid: auxiliary_stabilisation"):
        measure_chunk_latency("dp", "coating", checkpoints["dp"], chunks=1, warmup=0, stage="buffing")


def test_several_policies_are_timed_interleaved_in_their_own_envs(monkeypatch, checkpoints):
    import srdp_bench.policy_bench as pb

    order = []
    real = pb._ChunkTimer.next_chunk
    monkeypatch.setattr(pb._ChunkTimer, "next_chunk", lambda self, record: (order.append(self.name), real(self, record)))
    out = pb.measure_chunk_latencies(["dp", "acp"], "coating", checkpoints, chunks=2, warmup=1)
    assert order == ["dp", "acp"] * 3
    assert {k: v["n"] for k, v in out.items()} == {"dp": 2, "acp": 2}
    order.clear()
    out = pb.measure_chunk_latencies(["dp"], "coating", checkpoints, chunks=1, warmup=0, backends=["frozen", "eager"])
    assert order == ["dp", "dp"] and {k: v["sampling"] for k, v in out.items()} == {"dp@frozen": "frozen",
                                                                                    "dp@eager": "eager"}


def test_training_throughput_runs_for_acp_on_synthetic_demos_of_the_tasks_sizes(tmp_path):
    """ACP relabels the demos' 18-d actions with the measured force: the synthetic stand-in must have both."""
    out = measure_train_throughput("acp", "coating", tmp_path / "no-checkpoint.pt", demos=tmp_path / "none.h5",
                                      steps=1, warmup=0, threads=1, batch_size=4)
    assert out["data"] == "synthetic" and out["samples_per_s"] > 0 and out["config_from"] == "defaults"


def test_training_throughput_of_a_shipped_checkpoint_that_was_initialised_from_another_run(tmp_path):
    """srdp_coating.pt records ``init_from`` (a file of the machine that trained it): the bench times
    a step from fresh weights instead of stopping on that missing file."""
    from srdp_bench.diffusion.checkpoint import default_checkpoint_path, load_checkpoint

    ck = default_checkpoint_path("srdp", "coating")
    assert load_checkpoint(ck, policy="srdp")["meta"]["train_config"].get("init_from")
    out = measure_train_throughput("srdp", "coating", ck, demos=tmp_path / "none.h5", steps=1, warmup=0,
                                   threads=1, batch_size=4)
    assert out["samples_per_s"] > 0 and out["config_from"] != "defaults"


def test_full_comparison_projection_spans_the_experts_length_to_the_episode_cap(tmp_path, capsys):
    from srdp_bench.bench import main as bench_main
    from srdp_bench.comparison_time import project_comparison, render_measured
    from srdp_bench.evaluation.wall_clock import record_invocation

    proj = project_comparison(6.0, {"dp": 4.0, "srdp": 5.0}, episodes=24, steps_low=900, steps_cap=1500, workers=2)
    assert proj["policies"]["dp"]["low_s"] == 24 * 900 * 0.010 / 2
    assert proj["policies"]["srdp"]["cap_s"] == 24 * 1500 * 0.011 / 2
    assert proj["total_cap_s"] == proj["policies"]["dp"]["cap_s"] + proj["policies"]["srdp"]["cap_s"]
    assert project_comparison(6.0, {"dp": 4.0}, episodes=24, steps_low=None, steps_cap=1500, workers=2)["total_low_s"] is None
    record_invocation(tmp_path, started=0.0, elapsed_s=600.0, episodes=96, workers=2, executor="local",
                      policies=["dp", "srdp"], tasks=["coating", "inner"])
    record_invocation(tmp_path, started=0.0, elapsed_s=300.0, episodes=96, workers=2, executor="local",
                      policies=["hil", "acp"], tasks=["coating", "inner"])
    assert "192 episodes in 15.0 min of wall-clock over 2 invocation(s) on 2 worker(s)" in render_measured(tmp_path)
    assert bench_main(["--comparison-run", str(tmp_path / "nowhere"), "--skip-step", "--skip-expert"]) == 2
    assert "--comparison-run" in capsys.readouterr().err
