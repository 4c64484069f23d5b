"""``python -m srdp_bench.learning_curves RUN_DIR [RUN_DIR ...] --out FIG.png``: success against steps.

Reads each training run's periodic evaluations (``--eval-every-epochs``: ``summary.json`` when the
run has finished, else the resumable ``last.pt``), or a folder of evaluations made after the fact
from checkpoints the run saved along the way: ``FOLDER/step-NNNNNNN/``, each the ``--out`` of one
``srdp-eval --checkpoint <the checkpoint at that step> --seeds ...`` (the step is the sub-folder's
number; their rows are scored as the train CLI scores its own). It plots, per run, the average stage success,
the average transition success and each stage's success against optimizer steps (up to three
panels a row, each titled with the run's policy, task and folder name). It prints the
same numbers as a Markdown table, for docs/training.md.

Success is all-or-nothing per stage, so a policy that is learning to polish shows nothing until a
stage passes every quality check. Where the run kept the harness rows of its evaluations
(``eval/step-NNNNNNN.jsonl``), each process stage's mean *coverage* (the fraction of its band the
disc worked, over the episodes that reached the stage) is plotted too, dotted, and tabulated: the
graded signal of polishing progress.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import tyro


def eval_history(run_dir: Path) -> tuple[str, list[dict]]:
    """(label "policy/task (folder name)", the run's evaluation records) from ``summary.json`` or
    ``last.pt``, else from a folder of ``step-NNNNNNN/`` evaluations (:func:`snapshot_history`)."""
    summary = run_dir / "summary.json"
    if summary.is_file():
        s = json.loads(summary.read_text())
        return f"{s['policy']}/{s['task']} ({run_dir.name})", with_coverage(run_dir, list(s.get("evals") or []))
    from srdp_bench.training import STEP_PREFIX

    last = run_dir / "last.pt"
    if not last.is_file():
        if any(run_dir.glob(f"{STEP_PREFIX}*/episodes.jsonl")):
            return snapshot_history(run_dir)
        raise FileNotFoundError(f"{run_dir}: no summary.json or last.pt (not a training run folder) and no "
                                f"{STEP_PREFIX}N/episodes.jsonl (not a folder of evaluations per step)")
    import torch

    p = torch.load(last, map_location="cpu", weights_only=False)
    cfg = p["meta"]["train_config"]
    return f"{cfg['policy']}/{cfg['task']} ({run_dir.name})", with_coverage(run_dir, list(p["train_state"]["eval_history"]))


def snapshot_history(folder: Path) -> tuple[str, list[dict]]:
    """(label, records) from ``folder/step-NNNNNNN/``, each a harness run folder of one checkpoint."""
    from srdp_bench.evaluation.rows import read_rows
    from srdp_bench.training import STEP_PREFIX, eval_scalars

    evals, label = [], None
    for sub in sorted(folder.glob(f"{STEP_PREFIX}*/episodes.jsonl")):
        name = sub.parent.name
        if not name[len(STEP_PREFIX):].isdigit():
            raise ValueError(f"{sub.parent}: name it {STEP_PREFIX}<optimizer steps>, e.g. {STEP_PREFIX}0008000")
        rows = read_rows(sub)
        if not rows:
            continue
        first = rows[0]
        label = label or f"{first.get('policy', '?')}/{first.get('task', '?')} ({folder.name})"
        evals.append(dict(step=int(name[len(STEP_PREFIX):]), epoch="-", seeds=sorted(int(r["seed"]) for r in rows),
                          scalars=eval_scalars(rows), coverage=mean_coverage(rows)))
    evals.sort(key=lambda e: e["step"])
    return label or f"({folder.name})", evals


def coverage_at(run_dir: Path, step: int) -> dict[str, float]:
    """{stage: mean coverage} of the process stages in the evaluation rows the run wrote at ``step``
    (``eval/step-NNNNNNN.jsonl``); {} without that file."""
    from srdp_bench.training import step_name

    path = run_dir / "eval" / f"{step_name(step)}.jsonl"
    if not path.is_file():
        return {}
    rows = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        try:
            rows.append(json.loads(line) if line.strip() else {})
        except ValueError:
            raise ValueError(f"{path}: line {i} is not a JSON row") from None
    return mean_coverage(rows)


def mean_coverage(rows: list[dict]) -> dict[str, float]:
    """{stage: mean coverage} of the process stages in harness rows, over the episodes that reached each stage."""
    from srdp_bench.tasks.task_config import PROCESS_KINDS   # the stage kinds whose rows carry a coverage

    values: dict[str, list[float]] = {}
    for row in rows:
        for name, st in (row.get("stages") or {}).items():
            cov = (st.get("signals") or {}).get("coverage")
            if st.get("kind") in PROCESS_KINDS and cov is not None and "not_reached" not in (st.get("flags") or []):
                values.setdefault(name, []).append(float(cov))
    return {name: sum(v) / len(v) for name, v in values.items()}


def with_coverage(run_dir: Path, evals: list[dict]) -> list[dict]:
    """The evaluation records with a ``coverage`` entry each (see :func:`coverage_at`)."""
    return [dict(e, coverage=coverage_at(run_dir, int(e["step"]))) for e in evals]


def _coverage_stages(evals: list[dict]) -> list[str]:
    return list(dict.fromkeys(name for e in evals for name in e.get("coverage", {})))


def table(label: str, evals: list[dict]) -> str:
    """Markdown rows: step, epoch, average success, average transition, each stage's success."""
    if not evals:
        return f"{label}: no evaluations yet\n"
    stages = [k[len("success/"):] for k in evals[0]["scalars"] if k.startswith("success/") and k != "success/average"]
    covered = _coverage_stages(evals)
    head = ("| step | epoch | avg success | avg transition | " + " | ".join(stages)
            + "".join(f" | coverage {st}" for st in covered) + " |")
    lines = [f"**{label}** (seeds {evals[0]['seeds'][0]}-{evals[0]['seeds'][-1]})", "", head,
             "|" + "---|" * (4 + len(stages) + len(covered))]
    for e in evals:
        sc = e["scalars"]
        cells = [f"{sc[f'success/{st}']:.2f}" for st in stages]
        cells += [f"{e['coverage'][st]:.2f}" if st in e.get("coverage", {}) else "-" for st in covered]
        lines.append(f"| {e['step']} | {e['epoch']} | {sc['success/average']:.2f} | {sc['transition/average']:.2f} | "
                     + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot(runs: list[tuple[str, list[dict]]], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(len(runs), 3)
    rows = -(-len(runs) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.5 * cols, 3.8 * rows), squeeze=False)
    for ax in axes.flat[len(runs):]:
        ax.set_visible(False)
    for ax, (label, evals) in zip(axes.flat, runs):
        steps = [e["step"] for e in evals]
        for key, style in (("success/average", "k-o"), ("transition/average", "k--s")):
            ax.plot(steps, [e["scalars"][key] for e in evals], style, label=key.replace("/", " "), lw=2)
        for key in (evals[0]["scalars"] if evals else {}):
            if key.startswith("success/") and key != "success/average":
                ax.plot(steps, [e["scalars"][key] for e in evals], ".-", alpha=0.6, label=key[len("success/"):])
        for name in _coverage_stages(evals):
            pts = [(e["step"], e["coverage"][name]) for e in evals if name in e.get("coverage", {})]
            ax.plot([x for x, _ in pts], [y for _, y in pts], ":^", alpha=0.8, label=f"coverage {name}")
        ax.set_title(label)
        ax.set_xlabel("optimizer steps")
        ax.set_ylabel("success (coverage dotted) on the eval seeds")
        ax.set_ylim(-0.05, 1.05)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    from srdp_bench.atomic_io import atomic_write_bytes
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(out, buf.getvalue())


@dataclass
class CurvesConfig:
    """Plot success against training steps from training run folders."""

    runs: tyro.conf.Positional[tuple[Path, ...]]
    """training run folders (--out of python -m srdp_bench.train), or folders of step-N/ evaluations"""
    out: Path | None = None
    """PNG to write (default: print the tables only)"""


def main(argv: list[str] | None = None) -> int:
    cfg = tyro.cli(CurvesConfig, args=argv, prog="python -m srdp_bench.learning_curves")
    try:
        runs = [eval_history(Path(r)) for r in cfg.runs]
    except (FileNotFoundError, KeyError, ValueError) as exc:
        print(f"srdp_bench.learning_curves: {exc}", file=sys.stderr)
        return 2
    for label, evals in runs:
        print(table(label, evals))
    if cfg.out is not None:
        plot(runs, cfg.out)
        print(f"wrote {cfg.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
