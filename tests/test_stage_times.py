"""Time on each stage's clock, read back from result rows (``python -m srdp_bench.stage_times``)."""

from __future__ import annotations

import gzip
import json

from srdp_bench.stage_times import load_rows, main, stage_clock

WORKFLOW = ["auxiliary_stabilisation", "square_hole_polishing", "circular_hole_polishing"]


def _row(stages: dict, *, prompt_reason=None, transitions=None, policy="dp", seed=1) -> dict:
    return {"task": "coating", "task_version": "coating-1.2", "group": 0, "trial": seed, "seed": seed,
            "policy": policy, "status": "ok", "workflow": WORKFLOW, "prompt_reason": prompt_reason or {},
            "transitions": transitions or {}, "stages": stages}


def _stage(end, success=True, flags=()):
    return {"done": end is not None, "end_step": end, "success": success, "flags": list(flags)}


def test_the_clock_runs_from_the_previous_end_and_restarts_at_a_prompt():
    row = _row({"auxiliary_stabilisation": _stage(70),
                "square_hole_polishing": _stage(900, False, ["timeout"]),
                "circular_hole_polishing": _stage(1300)},
               prompt_reason={"circular_hole_polishing": "failed_transition"},
               transitions={"circular_hole_polishing": {"step": 1060}})
    clocks = stage_clock(row)
    assert [c.steps for c in clocks.values()] == [70, 830, 240]      # 1300 - 1060: the prompt restarted it
    assert clocks["square_hole_polishing"].timed_out and not clocks["square_hole_polishing"].success
    assert clocks["circular_hole_polishing"].prompted and clocks["circular_hole_polishing"].success


def test_a_skipped_to_stage_starts_at_the_previous_end_and_unjudged_stages_are_left_out():
    row = _row({"auxiliary_stabilisation": _stage(80), "square_hole_polishing": _stage(None, False),
                "circular_hole_polishing": _stage(None, False)},
               prompt_reason={"square_hole_polishing": "skip"})
    assert {k: c.steps for k, c in stage_clock(row).items()} == {"auxiliary_stabilisation": 80}


def test_the_table_reads_leaderboard_rows_and_relates_passes_to_the_expert(tmp_path, capsys):
    rows = [_row({"auxiliary_stabilisation": _stage(100), "square_hole_polishing": _stage(400),
                  "circular_hole_polishing": _stage(700)}, policy="expert"),
            _row({"auxiliary_stabilisation": _stage(150), "square_hole_polishing": _stage(950, False, ["timeout"]),
                  "circular_hole_polishing": _stage(None, False)}, seed=2)]
    path = tmp_path / "run.rows.jsonl.gz"
    path.write_bytes(gzip.compress("".join(json.dumps(r) + "\n" for r in rows).encode()))
    assert len(load_rows(path)) == 2
    assert main([str(path)]) == 0
    out = capsys.readouterr().out
    assert "| dp | auxiliary_stabilisation | 1 | 1 | 150 | 150 | 0 |" in out and "| 1.50 |" in out
    assert "| dp | square_hole_polishing | 1 | 0 |  |  | 1 |" in out


def test_a_missing_source_is_one_line_naming_it(tmp_path, capsys):
    assert main([str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "nope" in err
    (tmp_path / "empty").mkdir()
    assert main([str(tmp_path / "empty")]) == 2
    assert "no episodes.jsonl" in capsys.readouterr().err
