"""The policy side of ``python -m srdp_bench.bench``: where latency is measured and how it is compared."""

import pytest

from srdp_bench.bench import BenchConfig, latency_ratios, latency_stage
from srdp_bench.policy_bench import measure_chunk_latency


def test_latency_stage_defaults_to_the_first_polishing_stage():
    assert latency_stage(BenchConfig(task="coating")) == "square_hole_polishing"
    assert latency_stage(BenchConfig(task="inner")) == "chamfer_refinement"
    assert latency_stage(BenchConfig(task="coating", latency_stage="none")) is None
    assert latency_stage(BenchConfig(task="coating", latency_stage="vacuum_cleaning")) == "vacuum_cleaning"


def test_latency_ratios_are_against_dp_measured_in_the_same_run():
    rec = {name: {"chunk_latency": {"p50_ms": ms}} for name, ms in (("dp", 20.0), ("srdp", 24.0), ("hil", 18.0))}
    assert latency_ratios(rec) == {"srdp": pytest.approx(1.2), "hil": pytest.approx(0.9)}
    assert latency_ratios({"srdp": rec["srdp"]}) == {}


def test_chunk_latency_runs_in_the_requested_stage_and_rejects_unknown_ones():
    out = measure_chunk_latency("dp", "coating", chunks=2, warmup=0, stage="circular_hole_polishing")
    assert out["stage"] == "circular_hole_polishing" and out["n"] == 2
    assert out["per_step_ms"] > 0 and out["p50_ms"] > 0
    assert out["parts"] == {}                              # DP reports no hook timings
    with pytest.raises(ValueError, match="valid: auxiliary_stabilisation"):
        measure_chunk_latency("dp", "coating", chunks=1, warmup=0, stage="buffing")


def test_several_policies_are_timed_interleaved_in_their_own_envs(monkeypatch):
    import srdp_bench.policy_bench as pb

    order = []
    real = pb._ChunkTimer.next_chunk
    monkeypatch.setattr(pb._ChunkTimer, "next_chunk", lambda self, record: (order.append(self.name), real(self, record)))
    out = pb.measure_chunk_latencies(["dp", "acp"], "coating", chunks=2, warmup=1)
    assert order == ["dp", "acp"] * 3
    assert {k: v["n"] for k, v in out.items()} == {"dp": 2, "acp": 2}
