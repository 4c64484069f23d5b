"""Console scripts and packaging: every ``[project.scripts]`` entry is installed next to the
interpreter and answers ``--help`` with its module's tyro CLI; the ``python -m`` forms keep working;
LICENSE, CITATION.cff, the extras and the exact pins are what pyproject.toml says."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tomllib
from importlib import metadata
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
SCRIPTS = PYPROJECT["project"]["scripts"]
BIN = Path(sys.executable).parent
# a flag each script's --help must show: proof that it is that module's CLI
FLAGS = {
    "srdp-eval": "--policy", "srdp-train": "--demos", "srdp-demos": "--keep-failed",
    "srdp-leaderboard": "validate", "srdp-bench": "--skip-expert", "srdp-calibrate": "--task",
    "srdp-export": "lerobot", "srdp-tolerance": "--sigma-mm", "srdp-learning-curves": "training run folders",
    "srdp-media": "--from-video", "srdp-fit": "--spindle-on", "srdp-stage-times": "leaderboard .rows.jsonl.gz",
}
ENV = {**os.environ, "COLUMNS": "200"}


def _run(cmd: list[str], timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=ENV, cwd=ROOT)


def test_the_issue_s_scripts_are_declared():
    want = {"srdp-eval", "srdp-train", "srdp-demos", "srdp-leaderboard", "srdp-bench", "srdp-calibrate", "srdp-export"}
    assert want <= set(SCRIPTS)
    assert set(FLAGS) == set(SCRIPTS), "give every script a flag to look for in its --help"


def test_installed_entry_points_match_pyproject():
    try:
        eps = {ep.name: ep.value for ep in metadata.distribution("srdp-bench").entry_points
               if ep.group == "console_scripts"}
    except metadata.PackageNotFoundError:
        pytest.fail("srdp-bench is not installed: run bash scripts/setup.sh (pip install -e '.[test]')")
    assert eps == SCRIPTS, "the installed metadata is stale: re-run pip install -e ."
    for value in SCRIPTS.values():   # each target is a callable of its module
        module, func = value.split(":")
        assert callable(getattr(__import__(module, fromlist=[func]), func)), value


@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_console_script_answers_help(name):
    exe = BIN / name
    assert exe.is_file(), f"{exe} missing: run bash scripts/setup.sh (pip install -e '.[test]')"
    proc = _run([str(exe), "--help"])
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "usage:" in proc.stdout and FLAGS[name] in proc.stdout, proc.stdout[-2000:]


@pytest.mark.parametrize("module", ["srdp_bench.demos", "srdp_bench.export"])
def test_python_m_forms_keep_working(module):
    proc = _run([sys.executable, "-m", module, "--help"])
    assert proc.returncode == 0 and "usage:" in proc.stdout, proc.stderr[-2000:]


def test_demos_cli_refuses_bad_options_with_status_2(capsys):
    """``cli`` (srdp-demos) is what ``python -m srdp_bench.demos`` ran before: tyro reports a bad
    option (the config's ValueError) with the valid names and exits 2."""
    from srdp_bench.demos import cli

    with pytest.raises(SystemExit) as exc:
        cli(["--task", "cavity"])
    assert exc.value.code == 2
    assert "unknown task 'cavity'; valid: coating, inner" in capsys.readouterr().err


def test_license_matches_pyproject():
    project = PYPROJECT["project"]
    assert project["license"] == "MIT" and "LICENSE" in project.get("license-files", [])
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License") and "Copyright (c) 2026 The srdp-bench developers" in text
    assert "Permission is hereby granted, free of charge" in text


def test_citation_names_the_software_and_the_srdp_paper():
    text = (ROOT / "CITATION.cff").read_text()
    assert re.search(r"^cff-version: 1\.2\.0$", text, re.M) and re.search(r"^type: software$", text, re.M)
    assert f'version: "{PYPROJECT["project"]["version"]}"' in text and "license: MIT" in text
    assert "references:" in text and "type: article" in text
    assert "Stage-Aware and Roughness-Constrained Diffusion Policy for Multi-Stage Robotic Polishing" in text
    try:
        import yaml
    except ImportError:
        return
    doc = yaml.safe_load(text)
    ref = doc["references"][0]
    assert ref["authors"][0] == {"given-names": "Shuai", "family-names": "Ke", "affiliation": ref["authors"][0]["affiliation"]}
    assert len(ref["authors"]) == 10


def test_extras_and_pins():
    project = PYPROJECT["project"]
    core = [d.replace(" ", "") for d in project["dependencies"]]
    for name in ("torch", "mani-skill", "sapien"):
        assert any(re.fullmatch(rf"{name}==\d+(\.\d+)*", d) for d in core), f"{name} must be pinned exactly"
    assert not any(d.startswith(("tensorboard", "pyarrow", "ray")) for d in core), "the core install stays lean"
    extras = project["optional-dependencies"]
    assert any(d.startswith("tensorboard") for d in extras["train"])
    assert any(d.startswith("pyarrow") for d in extras["export"])
    assert any(re.fullmatch(r"ray==\d+(\.\d+)*", d.replace(" ", "")) for d in extras["distributed"]), \
        "every node of a Ray cluster runs the same Ray: pin it exactly"
    for need in ("pytest", "tensorboard", "pyarrow", "ray"):
        assert any(d.startswith(need) for d in extras["test"]), f"the test extra needs {need}"
    assert not any("torch" in d for group in extras.values() for d in group), "no extra may pull another torch"
