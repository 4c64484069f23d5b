"""PNG figures (matplotlib, Agg backend) from summaries and rows.

Run directory (one task x one policy): ``failure_types.png`` (stacked bar of failure-event shares,
like the paper's failure figure), ``success_transition.png`` (average and per-stage success and
transition success, error bars = std over groups), ``roughness_points.png`` (final Ra per
measurement point, mean ± std with the per-episode values, initial mean and the target band),
``chamfer_widths.png`` (when the task has chamfers: width per location and its distribution),
``violation_rates.png`` (when steps were monitored: the share of monitored process steps whose executed
(F, v, omega) broke each constraint).
Comparison directory: the same figures with one bar/series per method, suffixed ``_<task>``
(``failure_types.png`` has one panel per task).
"""

from __future__ import annotations

import math
from pathlib import Path

from .metrics import CATEGORIES, chamfer_records
from .tables import pretty

COLORS = {"STF": "#d62728", "CSF": "#1f77b4", "PPF": "#ff7f0e", "OTH": "#7f7f7f"}


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
    _plt().close(fig)
    tmp.replace(path)
    return path


def failure_types_png(panels: list[tuple[str, list[tuple[str, dict]]]], path: Path, *,
                      key: str = "failure_types") -> Path:
    """Stacked bars of failure shares; ``panels = [(title, [(label, summary), ...]), ...]``."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(panels), figsize=(max(3.2, 1.3 + 1.1 * max(len(e) for _, e in panels))
                                                      * len(panels), 3.6), squeeze=False)
    for ax, (title, entries) in zip(axes[0], panels):
        labels = [lab for lab, _ in entries]
        bottom = [0.0] * len(entries)
        for c in CATEGORIES:
            vals = [100 * (s[key]["share"][c] or 0.0) for _, s in entries]
            ax.bar(labels, vals, bottom=bottom, color=COLORS[c], label=c, width=0.6)
            for i, v in enumerate(vals):
                if v >= 6:
                    ax.text(i, bottom[i] + v / 2, f"{v:.0f}", ha="center", va="center", fontsize=8, color="white")
            bottom = [b + v for b, v in zip(bottom, vals)]
        for i, (_, s) in enumerate(entries):
            n = s[key]["total"]
            ax.text(i, (bottom[i] if n else 0) + 2, f"n={n}" if n else "no failures", ha="center", va="bottom",
                    fontsize=8)
        ax.set_ylim(0, 115)
        ax.set_ylabel("% of failure events" if key == "failure_types" else "% of failed trials")
        ax.set_title(title, fontsize=10)
        ax.tick_params(axis="x", labelrotation=20 if len(entries) > 3 else 0)
    axes[0][-1].legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8, frameon=False)
    return _save(fig, path)


def success_transition_png(entries: list[tuple[str, dict]], path: Path, title: str = "") -> Path:
    """(a) average subtask success and transition success per method, (b)/(c) per stage."""
    plt = _plt()
    stages = entries[0][1]["stages"]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8), gridspec_kw={"width_ratios": [1, 2, 2]})
    m = len(entries)
    width = 0.8 / max(m, 1)

    def bars(ax, keys, getter, xlabels):
        for i, (label, s) in enumerate(entries):
            means, errs = [], []
            for k in keys:
                r = getter(s, k)
                means.append(r["mean"] if r and r.get("mean") is not None else 0.0)
                errs.append(r["std"] if r and r.get("std") is not None else 0.0)
            xs = [j + (i - (m - 1) / 2) * width for j in range(len(keys))]
            n_err = len(s.get("errors") or [])
            ax.bar(xs, means, width=width * 0.95, yerr=errs, capsize=3,
                   label=label + (f" ({n_err} error rows: failures)" if n_err else ""))
        ax.set_xticks(range(len(keys)))
        ax.set_xticklabels(xlabels, fontsize=8, rotation=15)
        ax.set_ylim(0, 1.1)
        ax.grid(axis="y", alpha=0.3)

    bars(axes[0], ["success", "transition"], lambda s, k: s["average"][k], ["Avg. succ.", "Avg. trans."])
    axes[0].set_ylabel("rate (mean ± std over groups)")
    axes[0].set_title("(a) averages", fontsize=10)
    bars(axes[1], stages, lambda s, k: s["success"].get(k), [pretty(x) for x in stages])
    axes[1].set_title("(b) subtask success", fontsize=10)
    tstages = stages[1:]
    if tstages:
        bars(axes[2], tstages, lambda s, k: s["transition"].get(k), [pretty(x) for x in tstages])
    axes[2].set_title("(c) transition success", fontsize=10)
    axes[2].legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8, frameon=False)
    if title:
        fig.suptitle(title, fontsize=11)
    return _save(fig, path)


def roughness_png(entries: list[tuple[str, dict, list[dict]]], path: Path, title: str = "") -> Path | None:
    """Final Ra per measurement point per region; ``entries = [(label, summary, rows), ...]``."""
    regions = sorted({reg for _, s, _ in entries for reg in s["roughness"]})
    if not regions:
        return None
    plt = _plt()
    fig, axes = plt.subplots(1, len(regions), figsize=(5.2 * len(regions), 3.6), squeeze=False)
    m = len(entries)
    for ax, reg in zip(axes[0], regions):
        band_done = False
        for i, (label, s, rows) in enumerate(entries):
            r = s["roughness"].get(reg)
            if not r:
                continue
            off = (i - (m - 1) / 2) * 0.18
            xs = [p["index"] + 1 + off for p in r["points"]]
            color = f"C{i}"    # one colour per method, as in the bar figures
            ax.errorbar(xs, [p["final"]["mean"] for p in r["points"]], yerr=[p["final"]["std"] or 0 for p in r["points"]],
                        fmt="o-", capsize=3, ms=4, color=color, label=f"{label} final")
            for row in rows:
                fin = (row.get("ra_points", {}).get(reg) or {}).get("final") or []
                ax.scatter([k + 1 + off for k in range(len(fin))], fin, s=6, alpha=0.25, color="k", zorder=1)
            ax.plot(xs, [p["initial_mean"] for p in r["points"]], "x--", alpha=0.6, color=color, label=f"{label} initial")
            if not band_done and r.get("target") and r.get("log_tolerance") is not None:
                lo, hi = r["target"] * math.exp(-r["log_tolerance"]), r["target"] * math.exp(r["log_tolerance"])
                ax.axhspan(lo, hi, color="green", alpha=0.12, label="target band")
                ax.axhline(r["target"], color="green", lw=0.8)
                band_done = True
        ax.set_xlabel("measurement point")
        ax.set_ylabel("Ra (µm)")
        stage = next((s["roughness"][reg].get("stage") for _, s, _ in entries if reg in s["roughness"]), None)
        ax.set_title(f"{reg} ({pretty(stage or reg)})", fontsize=10)
        ax.grid(alpha=0.3)
    axes[0][-1].legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8, frameon=False)
    if title:
        fig.suptitle(title, fontsize=11)
    return _save(fig, path)


def chamfer_png(entries: list[tuple[str, dict, list[dict]]], path: Path, title: str = "") -> Path | None:
    """(a) chamfer width per location (mean ± std), (b) distribution of all widths, per method."""
    entries = [e for e in entries if e[1].get("chamfer")]
    if not entries:
        return None
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
    m = len(entries)
    data, labels = [], []
    for i, (label, s, rows) in enumerate(entries):
        locs = s["chamfer"]["locations"]
        off = (i - (m - 1) / 2) * 0.18
        axes[0].errorbar([k + 1 + off for k in range(len(locs))], [d["mean"] for d in locs],
                         yerr=[d["std"] or 0 for d in locs], fmt="o-", capsize=3, ms=4, color=f"C{i}", label=label)
        vals = [v for c in chamfer_records(rows) for v in c["width_mm"] if v is not None]
        data.append(vals)
        labels.append(label)
    band = (entries[0][1]["chamfer"].get("spec") or {}).get("width_band")
    if isinstance(band, (list, tuple)) and len(band) == 2:
        for ax in axes:
            ax.axhspan(band[0], band[1], color="green", alpha=0.12, label="width band" if ax is axes[0] else None)
    axes[0].set_xlabel("sampling location")
    axes[0].set_ylabel("chamfer width (mm)")
    axes[0].set_title("(a) width per location", fontsize=10)
    axes[0].grid(alpha=0.3)
    axes[0].legend(fontsize=8, frameon=False)
    axes[1].boxplot(data, showmeans=True)
    axes[1].set_xticks(range(1, len(labels) + 1))
    axes[1].set_xticklabels(labels)
    axes[1].set_ylabel("chamfer width (mm)")
    axes[1].set_title("(b) distribution", fontsize=10)
    axes[1].grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=11)
    return _save(fig, path)


def violations_png(entries: list[tuple[str, dict]], path: Path, title: str = "") -> Path | None:
    """Share of monitored steps breaking each constraint (all process stages), one bar per method.

    ``entries = [(label, summary), ...]``; the rates are ``summary["violations"]["all"]`` (percent
    on the y axis, the count of offending steps over each bar). None when no method has monitored steps.
    """
    from .runner import VIOLATIONS

    entries = [(lab, s["violations"]["all"]) for lab, s in entries if (s.get("violations") or {}).get("all")]
    if not entries:
        return None
    plt = _plt()
    kinds = list(VIOLATIONS) + ["any"]
    m = len(entries)
    width = 0.8 / m
    fig, ax = plt.subplots(figsize=(max(6.0, 1.1 * len(kinds) + 0.5 * m), 3.6))
    top = 0.0
    for i, (label, v) in enumerate(entries):
        xs = [j + (i - (m - 1) / 2) * width for j in range(len(kinds))]
        vals = [100 * ((v["rates"].get(k) or {}).get("mean") or 0.0) for k in kinds]
        top = max(top, *vals)
        ax.bar(xs, vals, width=width * 0.95, label=f"{label} ({v['steps']} steps)")
        for x, k, val in zip(xs, kinds, vals):
            n = (v["rates"].get(k) or {}).get("k")
            if n is not None:
                ax.text(x, val, str(n), ha="center", va="bottom", fontsize=7)
    ax.set_xticks(range(len(kinds)))
    ax.set_xticklabels([k.replace("_", " ") for k in kinds], fontsize=8, rotation=15)
    ax.set_ylim(0, max(1.0, top * 1.15))
    ax.set_ylabel("% of monitored steps")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8, frameon=False)
    what = "constraint violations of the executed (F, v, ω)"
    ax.set_title(f"{title}: {what}" if title else what, fontsize=10)
    return _save(fig, path)


def write_run_plots(summary: dict, rows: list[dict], out_dir: Path) -> list[Path]:
    """The run directory's figures; returns the paths written."""
    out_dir = Path(out_dir)
    label = summary["policy"] or "policy"
    title = f"{summary['task']} — {label}"
    paths = [failure_types_png([(title, [(label, summary)])], out_dir / "failure_types.png"),
             success_transition_png([(label, summary)], out_dir / "success_transition.png", title)]
    for p in (roughness_png([(label, summary, rows)], out_dir / "roughness_points.png", title),
              chamfer_png([(label, summary, rows)], out_dir / "chamfer_widths.png", title),
              violations_png([(label, summary)], out_dir / "violation_rates.png", title)):
        if p is not None:
            paths.append(p)
    return paths


def write_compare_plots(by_task: dict[str, dict[str, dict]], rows: dict[str, dict[str, list[dict]]],
                        policies: list[str], out_dir: Path, *, ablation: bool = False) -> list[Path]:
    """Comparison figures; ``by_task[task][policy]`` summaries, ``rows[task][policy]`` rows."""
    out_dir = Path(out_dir)
    tasks = [t for t in by_task if any(p in by_task[t] for p in policies)]
    key = "dominant_failure" if ablation else "failure_types"
    panels = [(t, [(p, by_task[t][p]) for p in policies if p in by_task[t]]) for t in tasks]
    paths = [failure_types_png(panels, out_dir / "failure_types.png", key=key)]
    for t in tasks:
        entries = [(p, by_task[t][p]) for p in policies if p in by_task[t]]
        paths.append(success_transition_png(entries, out_dir / f"success_transition_{t}.png", t))
        tri = [(p, s, rows[t][p]) for p, s in entries]
        for p in (roughness_png(tri, out_dir / f"roughness_points_{t}.png", t),
                  chamfer_png(tri, out_dir / f"chamfer_widths_{t}.png", t),
                  violations_png(entries, out_dir / f"violation_rates_{t}.png", t)):
            if p is not None:
                paths.append(p)
    return paths
