"""Calibration: the least-squares fit, the CLI config, the calibration file and its reader
(srdp_bench.calibrate, .calibration_passes, .law_fit, srdp_bench.process_model)."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
import torch

from srdp_bench import calibrate as cal
from srdp_bench import calibration_passes as passes
from srdp_bench import law_fit
from srdp_bench.process_model import (CalibratedLaw, CalibrationFileError, ProcessModel, calibration_path,
                                      process_stages)
from srdp_bench.tasks.task_config import load_task_config

# The shipped fits must be within this of the task file's nominal (paper) exponents. Why 0.05: the
# simulator perturbs every episode's law (log C std 0.05, exponent std 0.01), which both process
# stages of a calibration episode share; over the default ~24-episode grids this leaves standard
# errors of about 0.015-0.03 per exponent (cluster-robust by episode). 0.05 is 2-3 of those, wide
# enough for the noise, tight enough that a wrong sign, a unit slip or an unrelaxed grid (the
# pilot over all doses gave errors of 0.06-0.11) fails. docs/srdp-constraints.md lists the fits.
EXPONENT_TOL = 0.05
# Known deviation kept visible rather than hidden in a wide tolerance: on the inner task the chamfer
# stage's Ra falls faster with force than the nominal law (per-stage pilot fit alpha ~ -0.18 against
# -0.11; docs/srdp-constraints.md), which moves the shared alpha.
KNOWN_DEVIATIONS = {("inner", "alpha"): 0.10}


def _synthetic(alpha=-0.16, beta=-0.28, gamma=0.33, log_C=(0.0, 0.06), noise=0.0, n_rep=2, seed=0):
    rng = np.random.default_rng(seed)
    rows = []
    for F in (6.0, 12.0, 24.0):
        for w in (1500.0, 2500.0, 4000.0):
            for v in (0.016, 0.025, 0.04):
                for s, lc in zip(("a", "b"), log_C):
                    for _ in range(n_rep):
                        Fj = F * math.exp(0.02 * rng.standard_normal())   # achieved force scatters
                        y = lc + alpha * math.log(Fj / 10) + beta * math.log(w / 2000) + gamma * math.log(v / 0.04)
                        rows.append((s, Fj, w, v, y + noise * rng.standard_normal()))
    s, F, w, v, y = zip(*rows)
    return list(s), np.array(F), np.array(w), np.array(v), np.array(y)


def test_fit_recovers_known_exponents_exactly_without_noise():
    s, F, w, v, y = _synthetic()
    fit = law_fit.fit_log_linear(s, F, w, v, y, (10.0, 2000.0, 0.04), stages=["a", "b"])
    assert (fit.alpha, fit.beta, fit.gamma) == pytest.approx((-0.16, -0.28, 0.33), abs=1e-10)
    assert fit.log_C == pytest.approx({"a": 0.0, "b": 0.06}, abs=1e-10)
    assert fit.r2 == pytest.approx(1.0) and fit.residual_std < 1e-10


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fit_recovers_known_exponents_from_noisy_data(seed):
    truth = dict(alpha=-0.11, beta=-0.22, gamma=0.29)
    s, F, w, v, y = _synthetic(**truth, log_C=(math.log(0.82 * 1.15), math.log(0.82)), noise=0.05, seed=seed)
    fit = law_fit.fit_log_linear(s, F, w, v, y, (10.0, 2000.0, 0.04), stages=["a", "b"],
                             clusters=list(range(len(s))))
    for k, val in truth.items():
        assert abs(getattr(fit, k) - val) <= 4 * fit.stderr[k], (k, getattr(fit, k), fit.stderr[k])
        assert abs(getattr(fit, k) - val) <= 0.05
    assert fit.residual_std == pytest.approx(0.05, rel=0.25)
    assert set(fit.stderr_cluster) == set(fit.stderr)
    assert fit.n == len(s) and fit.dof == len(s) - 5


def test_fit_rejects_a_rank_deficient_design():
    s, F, w, v, y = _synthetic()
    with pytest.raises(ValueError, match="rank-deficient"):
        law_fit.fit_log_linear(s, F, np.full_like(w, 2000.0), v, y, (10.0, 2000.0, 0.04))
    with pytest.raises(ValueError, match="not in"):
        law_fit.fit_log_linear(s, F, w, v, y, (10.0, 2000.0, 0.04), stages=["a"])


def test_config_defaults_validation_and_seed_ranges():
    cfg = cal.CalibrateConfig(task="coating")
    assert cfg.out == calibration_path("coating")
    assert all(law_fit.dose(*p) >= cfg.min_dose for p in cfg.grid())
    assert len(cfg.grid()) < len(cfg.full_grid())            # the dose rule plans some points out
    with pytest.raises(ValueError, match="reserved"):
        cal.CalibrateConfig(task="coating", seed=5001)
    with pytest.raises(ValueError, match="reserved"):
        cal.CalibrateConfig(task="inner", seed=19990)          # runs into the paper protocol's 20001..
    from srdp_bench.evaluation.protocol import available_protocols, load_protocol
    for name in available_protocols():                     # every shipped protocol seed, read off the file
        for tp in load_protocol(name).tasks.values():
            for seed in (tp.seeds[0][0], tp.seeds[-1][-1]):
                with pytest.raises(ValueError, match="reserved"):
                    cal.CalibrateConfig(task="coating", seed=seed)
    with pytest.raises(ValueError, match="two distinct levels"):
        cal.CalibrateConfig(forces=(10.0, 10.0))
    with pytest.raises(ValueError, match="positive"):
        cal.CalibrateConfig(feeds=(0.02, -0.01))
    with pytest.raises(ValueError, match="no grid point"):
        cal.CalibrateConfig(min_dose=1e12)
    with pytest.raises(ValueError, match="exclude each other"):
        cal.CalibrateConfig(check=True, refit=True)


def test_default_grids_are_the_data_files_and_those_of_the_shipped_calibrations(tmp_path):
    """The defaults come from srdp_bench/data/calibration_grids.toml; the shipped calibration files
    were run on them (their recorded grid and dose threshold); a bad grids file is named."""
    for task in cal.TASKS:
        cfg = cal.CalibrateConfig(task=task)
        shipped = json.loads(calibration_path(task).read_text())
        assert [cfg.forces, cfg.rpms, cfg.feeds] == [tuple(shipped["grid"][k]) for k in ("forces", "rpms", "feeds")]
        assert cfg.min_dose == shipped["exclusion"]["min_dose"] == cal.DEFAULT_GRIDS[task]["min_dose"]
    bad = tmp_path / "grids.toml"
    bad.write_text("[coating]\nforces = [8.0]\n")
    with pytest.raises(ValueError, match=r"grids.toml: \[coating\] lacks rpms, feeds, min_dose"):
        cal.load_grids(bad)
    bad.write_text("[coating\n")
    with pytest.raises(ValueError, match="grids.toml: cannot read"):
        cal.load_grids(bad)


def test_cli_rejects_bad_options_without_running():
    assert cal.main(["--task", "coating", "--seed", "5001"]) == 2
    assert cal.main(["--task", "nope"]) == 2


def test_episode_plan_gives_every_stage_every_point_and_pairs_slow_with_fast():
    pts = [(10.0, v, 2000.0) for v in (0.01, 0.02, 0.03, 0.04)]
    plan = passes.episode_plan(pts, ["s1", "s2"], repeats=2)
    assert len(plan) == 8
    for stage in ("s1", "s2"):
        assert sorted(ep[stage] for ep in plan) == sorted(pts * 2)
    for ep in plan:
        assert ep["s1"][1] + ep["s2"][1] == pytest.approx(0.05)


def test_write_atomic_leaves_only_the_file(tmp_path):
    out = tmp_path / "sub" / "x.json"
    cal.write_atomic(out, {"a": 1})
    cal.write_atomic(out, {"a": 2})
    assert json.loads(out.read_text()) == {"a": 2}
    assert [p.name for p in out.parent.iterdir()] == ["x.json"]
    with pytest.raises(ValueError):
        cal.write_atomic(out, {"a": float("nan")})             # allow_nan=False: nothing half-written
    assert json.loads(out.read_text()) == {"a": 2} and len(list(out.parent.iterdir())) == 1


# ----------------------------------------------------------------------------- the shipped files
@pytest.mark.parametrize("task", ["coating", "inner"])
def test_shipped_calibration_is_close_to_the_nominal_exponents(task):
    law = CalibratedLaw.load(task)
    nominal = cal.nominal_law(task)
    for k in ("alpha", "beta", "gamma"):
        tol = KNOWN_DEVIATIONS.get((task, k), EXPONENT_TOL)
        assert abs(getattr(law, k) - nominal[k]) <= tol, (task, k, getattr(law, k), nominal[k])
    for stage, lc in law.log_C.items():        # per-stage C_s within 15 % of C * stage_factor
        assert abs(lc - nominal[f"log_C[{stage}]"]) <= 0.15, (stage, math.exp(lc))
    assert law.r2 > 0.8 and law.residual_std < 0.08


@pytest.mark.parametrize("task", ["coating", "inner"])
def test_shipped_calibration_matches_its_task_file_and_holds_only_fitted_values(task):
    model = ProcessModel.load(task)
    doc = json.loads(calibration_path(task).read_text())
    assert doc["task_version"] == load_task_config(task).version
    assert set(doc["law"]) == {"form", "units", "alpha", "beta", "gamma", "log_C", "C", "F_ref", "omega_ref", "v_ref"}
    assert doc["fit"]["n"] >= 20 and doc["provenance"]["package_version"]
    assert set(model.law.log_C) == set(model.stages)
    assert not any(k in json.dumps(doc) for k in ("stage_factor", "perturb_logC", "law_params"))


def test_check_reports_the_differences(capsys):
    report, ok = cal.check_file(calibration_path("coating"), "coating", tol=EXPONENT_TOL)
    assert ok and "alpha" in report and "nominal" in report


# ----------------------------------------------------------------------------- file errors
def _copy(tmp_path, task="coating"):
    dst = tmp_path / f"{task}.json"
    shutil.copy(calibration_path(task), dst)
    return dst, json.loads(dst.read_text())


def test_missing_file_error_names_the_file(tmp_path):
    path = tmp_path / "nope.json"
    with pytest.raises(CalibrationFileError, match="nope.json"):
        CalibratedLaw.from_file(path, task="coating")


@pytest.mark.parametrize("mutate, msg", [
    (lambda p, d: p.write_text("{not json"), "not readable JSON"),
    (lambda p, d: p.write_text(json.dumps({**d, "format": "other/9"})), "format"),
    (lambda p, d: p.write_text(json.dumps({**d, "task": "inner"})), "is for task 'inner'"),
    (lambda p, d: p.write_text(json.dumps({**d, "law": {k: v for k, v in d["law"].items() if k != "gamma"}})),
     "malformed"),
    (lambda p, d: p.write_text(json.dumps({**d, "law": {**d["law"], "alpha": "x"}})), "malformed"),
    (lambda p, d: p.write_text(json.dumps({**d, "law": {**d["law"], "F_ref": -1.0}})), "positive"),
])
def test_corrupt_file_error_names_the_file(tmp_path, mutate, msg):
    path, doc = _copy(tmp_path)
    mutate(path, doc)
    with pytest.raises(CalibrationFileError, match=msg) as exc:
        CalibratedLaw.from_file(path, task="coating")
    assert str(path) in str(exc.value)


def test_mismatched_file_error_names_the_file(tmp_path):
    path, doc = _copy(tmp_path)
    path.write_text(json.dumps({**doc, "task_version": "coating-0.9"}))
    with pytest.raises(CalibrationFileError, match="coating-0.9") as exc:
        ProcessModel.load("coating", path)
    assert str(path) in str(exc.value) and "re-run" in str(exc.value)
    path.write_text(json.dumps({**doc, "law": {**doc["law"], "log_C": {"square_hole_polishing": 0.0}}}))
    with pytest.raises(CalibrationFileError, match="calibrates stages") as exc:
        ProcessModel.load("coating", path)
    assert str(path) in str(exc.value)


# ----------------------------------------------------------------------------- the model
@pytest.fixture(scope="module")
def model():
    cfg = load_task_config("inner")
    law = CalibratedLaw(task="inner", task_version=cfg.version, alpha=-0.11, beta=-0.22, gamma=0.29,
                        log_C={"chamfer_refinement": math.log(0.943), "assembly_surface_polishing": math.log(0.82)},
                        F_ref=10.0, omega_ref=4000.0, v_ref=0.03, residual_std=0.05)
    return ProcessModel.load("inner", law)


def test_log_ra_is_batched_and_broadcasts(model):
    law = model.law
    F = torch.tensor([[5.0, 10.0], [20.0, 25.0]])
    got = law.log_ra(F, 4000.0, torch.tensor([0.02, 0.03]), "assembly_surface_polishing")
    expect = math.log(0.82) - 0.11 * torch.log(F / 10) + 0.29 * torch.log(torch.tensor([0.02, 0.03]) / 0.03)
    torch.testing.assert_close(got, expect)
    idx = torch.tensor([0, 1])        # indices into law.stages
    both = law.log_ra(torch.tensor([10.0, 10.0]), torch.tensor([4000.0, 4000.0]), torch.tensor([0.03, 0.03]), idx)
    torch.testing.assert_close(both, torch.tensor([math.log(0.943), math.log(0.82)]))
    F.requires_grad_(True)
    law.log_ra(F, 4000.0, 0.03, "chamfer_refinement").sum().backward()
    torch.testing.assert_close(F.grad, -0.11 / F.detach())


def test_strip_and_feed_for_agree_with_log_ra(model):
    for name, sp in model.stages.items():
        a, g, b = model.strip(name)
        v = model.law.feed_for(sp.target_ra, 12.0, sp.spindle_rpm, name)
        assert float(model.log_ra(12.0, v, name)) == pytest.approx(math.log(sp.target_ra))
        assert a * math.log(12.0) + g * math.log(v) - b == pytest.approx(0.0, abs=1e-12)


def test_process_stages_come_from_the_task_file():
    cfg = load_task_config("inner")
    specs = process_stages("inner")
    assert list(specs) == ["chamfer_refinement", "assembly_surface_polishing"]
    for name, sp in specs.items():
        row = next(s for s in cfg.stages if s.name == name)
        assert sp.index == row.index and sp.region == row["region"] and sp.dt == cfg.dt
        assert sp.force_band == tuple(row["force_band"]) and sp.feed_band == tuple(row["feed_band"])
        assert (sp.force_rate, sp.feed_rate, sp.target_ra, sp.log_tolerance, sp.spindle_rpm) == \
            (row["force_rate"], row["feed_rate"], row["target_ra"], row["log_tolerance"], row["spindle_rpm"])
        assert sp.max_force_step == pytest.approx(row["force_rate"] * cfg.dt)
    assert not hasattr(next(iter(specs.values())), "stage_factor")


def test_stage_table_covers_the_full_stage_list(model):
    t = model.table()
    assert t.is_process.tolist() == [False, False, True, True]
    g = t.gather(torch.tensor([2, 3, 0]))
    assert g["omega"].tolist() == [4000.0, 4000.0, 1.0]
    assert g["log_target"][0].item() == pytest.approx(math.log(0.95))


def test_refit_switches_regressors_without_the_env(tmp_path):
    path, doc = _copy(tmp_path)
    cfg = cal.CalibrateConfig(task="coating", refit=True, regressors="commanded", out=path, quiet=True,
                              min_dose=doc["exclusion"]["min_dose"])
    new = cal.refit_file(cfg, argv=["--refit"])
    assert new["fit"]["regressors"] == "commanded" and "refit" in new["provenance"]
    law = CalibratedLaw.from_file(path, task="coating")
    assert law.alpha == pytest.approx(new["law"]["alpha"])
    assert abs(law.alpha - doc["law"]["alpha"]) < 0.05       # the coating's achieved values track the commands


@pytest.mark.slow
def test_one_calibration_episode_records_sane_passes():
    cfg = cal.CalibrateConfig(task="coating", max_episodes=1, quiet=True)
    records, facts = passes.run_passes(cfg)
    assert facts["task_version"] == load_task_config("coating").version
    assert [r.stage for r in records] == ["square_hole_polishing", "circular_hole_polishing"]
    for r in records:
        assert r.included, r.reason
        assert r.F == pytest.approx(r.F_cmd, rel=0.1) and r.v == pytest.approx(r.v_cmd, rel=0.1)
        assert r.omega == pytest.approx(r.omega_cmd, rel=0.05) and r.n_points == 8
        assert 0.3 < math.exp(r.log_ra) < 1.5 < r.ra_initial
