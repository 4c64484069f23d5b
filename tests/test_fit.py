"""``python -m srdp_bench.fit``: the open-loop fit of a checkpoint on demonstration windows."""

import pytest

from srdp_bench.dataset import write_synthetic_demos
from srdp_bench.fit import FitConfig, main, measure_fit
from srdp_bench.train import main as train_main

TINY = ["--model.down-dims", "16", "32", "--model.n-groups", "4", "--model.step-embed-dim", "16",
        "--batch-size", "8", "--warmup-steps", "2", "--num-threads", "1", "--no-progress",
        "--position-targets", "world"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fit")
    demos = write_synthetic_demos(tmp / "coating_expert.h5", lengths=(20, 26), obs_dim=6, action_dim=18,
                                  pattern="smooth")
    ck = tmp / "dp.pt"
    assert train_main(["--policy", "dp", "--task", "coating", "--demos", str(demos), "--out", str(tmp / "run"),
                       "--steps", "3", "--export", str(ck), *TINY]) == 0
    return ck, demos


def test_fit_reports_each_arm_and_tool_mode_on_the_selected_windows(trained, capsys):
    ck, demos = trained
    res = measure_fit(FitConfig(checkpoint=ck, demos=(demos,), stage="stage_1", windows=7, batch=3))
    assert res["windows"] == 7 and res["stage"] == "stage_1"
    for arm in ("left", "right"):
        for key in ("horizontal_first_mm", "horizontal_mm", "vertical_mm"):
            v = res[f"{arm}_{key}"]
            assert 0 <= v["p50"] <= v["p90"] < float("inf")
    assert all(0 <= res[f"{m}_disagree"] <= 1 for m in ("spindle", "gripper", "vacuum"))
    assert main(["--checkpoint", str(ck), "--demos", str(demos), "--windows", "5"]) == 0
    assert "right_horizontal" in capsys.readouterr().out


def test_bad_stage_and_demos_that_do_not_fit_are_named(trained, tmp_path, capsys):
    ck, demos = trained
    assert main(["--checkpoint", str(ck), "--demos", str(demos), "--stage", "buffing"]) == 2
    assert "--stage buffing: not a stage of the checkpoint's task; valid: stage_0, stage_1" in capsys.readouterr().err
    other = write_synthetic_demos(tmp_path / "o.h5", lengths=(20,), obs_dim=5, action_dim=18)
    assert main(["--checkpoint", str(ck), "--demos", str(other)]) == 2
    assert "--demos: windows of 5 observations" in capsys.readouterr().err
