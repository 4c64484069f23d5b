"""Markdown tables from summaries (the same text prints to the console).

Error rows count as failures of every stage they did not finish; every rate with error rows
among its episodes says how many (``(E err)`` beside it).

* :func:`run_tables` (one task x one policy): per-stage success and transition success in the
  paper's Table 2/3 layout (mean ± std over groups, Average column), Wilson 95% intervals, the
  failure-type distribution, failure events per stage, roughness per measurement point, chamfer
  widths, constraint-violation rates and executed/achieved process values, errors, wall time.
* :func:`compare_tables` (several policies, one or more tasks): the Table 2/3 layout with one
  row pair per method, failure-type distributions, violation rates and machining quality side by
  side; with ``ablation=True`` also the ablation summary (paper Table 4: successes and transitions
  out of n per task).
"""

from __future__ import annotations

from .metrics import CATEGORIES


def pretty(stage: str) -> str:
    s = stage.replace("_", " ")
    return s[:1].upper() + s[1:]


def fmt(x, d: int = 2) -> str:
    return "--" if x is None else f"{x:.{d}f}"


def err_note(r: dict | None) -> str:
    """`` (E err)`` for a rate with E error rows among its episodes, else nothing."""
    return f" ({r['errors']} err)" if r and r.get("errors") else ""


def fmt_rate(r: dict | None, d: int = 2) -> str:
    if not r or r.get("mean") is None:
        return "--"
    body = f"{r['mean']:.{d}f}" if r.get("std") is None else f"{r['mean']:.{d}f} ± {r['std']:.{d}f}"
    return body + err_note(r)


def fmt_ci(r: dict | None) -> str:
    if not r or not r.get("ci95"):
        return "--"
    lo, hi = r["ci95"]
    return f"[{lo:.2f}, {hi:.2f}]"


def fmt_kn(r: dict | None) -> str:
    return "--" if not r or not r.get("n") else f"{r['k']}/{r['n']}{err_note(r)}"


def pct(x) -> str:
    return "--" if x is None else f"{100 * x:.1f}%"


def _table(header: list[str], rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def _stat(s: dict | None, d: int = 2) -> str:
    if not s or not s.get("n"):
        return "--"
    return f"{s['mean']:.{d}f} ± {s['std']:.{d}f} [{s['min']:.{d}f}, {s['max']:.{d}f}]"


def success_table(task: str, entries: list[tuple[str, dict]]) -> str:
    """Table 2/3 layout: Task | Method | Metric | stages... | Average."""
    stages = entries[0][1]["stages"]
    header = ["Task", "Method", "Metric"] + [pretty(s) for s in stages] + ["Average"]
    rows = []
    for i, (label, s) in enumerate(entries):
        rows.append([task if i == 0 else "", label, "Succ. Rate (↑)"]
                    + [fmt_rate(s["success"].get(st)) for st in stages]
                    + [fmt(s["average"]["success"]["mean"]) + err_note(s["average"]["success"])])
        rows.append(["", "", "Transition Succ (↑)"]
                    + ["--" if j == 0 else fmt_rate(s["transition"].get(st)) for j, st in enumerate(stages)]
                    + [fmt(s["average"]["transition"]["mean"]) + err_note(s["average"]["transition"])])
    return _table(header, rows)


def failure_table(entries: list[tuple[str, dict]], key: str = "failure_types") -> str:
    unit = "Events" if key == "failure_types" else "Failed trials"
    rows = []
    for label, s in entries:
        f = s[key]
        rows.append([label, f["total"]] + [f"{pct(f['share'][c])} ({f['counts'][c]})" if f["total"] else "--"
                                           for c in CATEGORIES])
    return _table(["Method", unit] + list(CATEGORIES), rows)


def violation_table(entries: list[tuple[str, dict]], *, by_stage: bool) -> str:
    from .runner import VIOLATIONS

    cols = VIOLATIONS + ("any",)
    header = (["Stage"] if by_stage else ["Method"]) + ["Steps"] + [c.replace("_", " ") for c in cols]
    rows = []
    for label, s in entries:
        items = [(k, v) for k, v in s["violations"].items() if k != "all"] if by_stage else \
            [("all", s["violations"].get("all"))]
        for k, v in items:
            if not v:
                rows.append([label] + ["--"] * (len(cols) + 1))
                continue
            name = pretty(k) if by_stage else label
            rows.append([name, v["steps"]] + [pct(v["rates"][c]["mean"]) if c in v["rates"] else "n/a" for c in cols])
    return _table(header, rows)


def roughness_table(s: dict) -> str:
    rows = []
    for reg, r in s["roughness"].items():
        band = "--"
        if r.get("target") and r.get("log_tolerance") is not None:
            import math

            lo, hi = r["target"] * math.exp(-r["log_tolerance"]), r["target"] * math.exp(r["log_tolerance"])
            band = f"{r['target']:.2f} [{lo:.2f}, {hi:.2f}]"
        for p in r["points"]:
            f = p["final"]
            rows.append([reg if p["index"] == 0 else "", band if p["index"] == 0 else "", p["index"] + 1,
                         fmt(p["initial_mean"]), f"{fmt(f['mean'])} ± {fmt(f['std'])}", fmt(f["min"]), fmt(f["max"]),
                         pct(p.get("in_band"))])
        f = r["final"]
        rows.append([f"**{reg} all**", "", f"{r['episodes']} ep", fmt(r["initial"]["mean"]),
                     f"{fmt(f['mean'])} ± {fmt(f['std'])}", fmt(f["min"]), fmt(f["max"]), pct(r.get("in_band"))])
    return _table(["Region", "Target (band)", "Point", "Initial mean", "Final mean ± std", "Min", "Max", "In band"],
                  rows)


def chamfer_table(entries: list[tuple[str, dict]]) -> str:
    rows = []
    for label, s in entries:
        c = s.get("chamfer")
        if not c:
            continue
        w = c["width_mm"]
        band = (c.get("spec") or {}).get("width_band")
        rows.append([label, c["episodes"], w["n"], f"{fmt(w['mean'], 3)} ± {fmt(w['std'], 3)}", fmt(w["min"], 3),
                     fmt(w["p05"], 3), fmt(w["p50"], 3), fmt(w["p95"], 3), fmt(w["max"], 3),
                     f"[{band[0]}, {band[1]}]" if band else "--", pct(c.get("in_band"))])
    return _table(["Method", "Episodes", "Values", "Mean ± std", "Min", "P05", "Median", "P95", "Max", "Band",
                   "In band"], rows)


def chamfer_location_table(s: dict) -> str:
    c = s["chamfer"]
    rows = [[i + 1, f"{fmt(d['mean'], 3)} ± {fmt(d['std'], 3)}", fmt(d["min"], 3), fmt(d["max"], 3)]
            for i, d in enumerate(c["locations"])]
    return _table(["Location", "Width mean ± std (mm)", "Min", "Max"], rows)


def process_table(s: dict) -> str:
    rows = []
    pairs = (("force", "force", "F (N)"), ("feed", "feed", "v (m/s)"), ("omega", "spindle_rpm", "ω (rpm)"))
    for st, p in s["process"].items():
        for i, (c, a, label) in enumerate(pairs):
            d = 4 if c == "feed" else (0 if c == "omega" else 2)
            rows.append([pretty(st) if i == 0 else "", p["steps"] if i == 0 else "", label,
                         _stat(p["commanded"].get(c), d), _stat(p["achieved"].get(a), d)])
        e = p.get("ra_logerr_nominal")
        rows.append(["", "", "log(Ra_nom/target)", _stat(e, 3), ""])
    return _table(["Stage", "Steps", "Quantity", "Executed command mean ± std [min, max]",
                   "Achieved mean ± std [min, max]"], rows)


def run_tables(s: dict) -> str:
    """All tables of one run (task x policy) as Markdown."""
    head = (f"## {s['task']} — {s['policy']}\n\n"
            f"Protocol `{s.get('protocol')}` ({s.get('protocol_version')}), env `{s.get('env_id')}` "
            f"({s.get('task_version')}); {s['episodes']} episodes in {s['groups']} group(s)"
            + (f", {len(s['errors'])} of them error row(s), counted as failures of every stage they did not finish"
               if s["errors"] else "")
            + (f"; {s['retried']} episode(s) run again after an error row (--resume) or a lost Ray actor"
               if s.get("retried") else "")
            + (f"; checkpoint `{s['checkpoint']}`" if s.get("checkpoint") else "")
            + (f"; workflow skips {', '.join(s['skipped'])}" if s.get("skipped") else "") + ".")
    parts = [head, "### Per-stage success and transition success (mean ± std over groups)",
             success_table(s["task"], [(s["policy"], s)])]
    rows = []
    for j, st in enumerate(s["stages"]):
        tr = s["transition"].get(st)
        rows.append([pretty(st), fmt_kn(s["success"][st]), fmt_ci(s["success"][st]),
                     "--" if j == 0 else fmt_kn(tr), "--" if j == 0 else fmt_ci(tr), s["prompted"].get(st, 0)])
    for label, key in (("Average over stages", "average"),):
        rows.append([f"**{label}**", fmt_kn(s[key]["success"]), fmt_ci(s[key]["success"]),
                     fmt_kn(s[key]["transition"]), fmt_ci(s[key]["transition"]), ""])
    rows.append(["**Workflow: every subtask**", fmt_kn(s["workflow_success"]), fmt_ci(s["workflow_success"]),
                 fmt_kn(s["all_transitions"]), fmt_ci(s["all_transitions"]), ""])
    rows.append(["**Autonomous (no prompt, all ok)**", fmt_kn(s["autonomous_success"]),
                 fmt_ci(s["autonomous_success"]), "", "", ""])
    parts += ["### Counts and 95% intervals (all episodes; per stage: Wilson; averages over stages: "
              "episode-level, see docs/evaluation.md)",
              _table(["Stage", "Succ. k/n", "Succ. 95% CI", "Trans. k/n", "Trans. 95% CI", "Prompted"], rows)]
    parts += ["### Failure-type distribution (share of failure events: failed subtasks and transitions)",
              failure_table([(s["policy"], s)]),
              "Dominant failure per failed trial (its first failure in workflow order):",
              failure_table([(s["policy"], s)], key="dominant_failure")]
    ev_rows = []
    for st, e in s["failure_events"].items():
        sub = ", ".join(f"{c} {n}" for c, n in e["stage"].items()) or "--"
        tr = ", ".join(f"{c} {n}" for c, n in e["transition"].items()) or "--"
        flags = ", ".join(f"{f} {n}" for f, n in e["flags"].items()) or "--"
        ev_rows.append([pretty(st), sub, tr, flags])
    if s["failure_types"]["total"]:
        parts += ["### Failure events per stage", _table(["Stage", "Subtask failures", "Transition failures",
                                                          "Signals (count)"], ev_rows)]
    else:
        parts += ["No failure events."]
    if s["roughness"]:
        parts += ["### Roughness at the measurement points (Ra, µm, at the end of the stage)", roughness_table(s)]
    if s.get("chamfer"):
        parts += ["### Chamfer widths (mm)", chamfer_table([(s["policy"], s)]), chamfer_location_table(s)]
    if s["violations"]:
        parts += ["### Constraint violations of the executed (F, v, ω) (share of monitored steps: polish/chamfer "
                  "stages, process mode: spindle on, F >= 0.5 N)", violation_table([(s["policy"], s)], by_stage=True),
                  "### Executed commands and achieved process values", process_table(s)]
    if s["errors"]:
        parts += ["### Error rows", _table(["Group", "Trial", "Seed", "Where", "Error"],
                                           [[e["group"], e["trial"], e["seed"], e["where"],
                                             f"{e['type']}: {(e['message'] or '')[:120]}"] for e in s["errors"]])]
    t = s["timing"]
    parts.append(f"Wall time {fmt(t['wall_s_total'], 1)} s in total, {fmt(t['wall_s_mean'], 2)} s per episode; "
                 f"{fmt(t['steps_mean'], 0)} control steps per episode on average.")
    return "\n\n".join(parts) + "\n"


def ablation_table(by_task: dict[str, dict[str, dict]], policies: list[str]) -> str:
    """Paper Table 4: per method and task, trials with every subtask ok / every transition ok."""
    tasks = list(by_task)
    header = ["Method"]
    for t in tasks:
        header += [f"{t} Succ.", f"{t} Trans."]
    rows = []
    for p in policies:
        row = [p]
        for t in tasks:
            s = by_task[t].get(p)
            row += ["--", "--"] if s is None else [fmt_kn(s["workflow_success"]), fmt_kn(s["all_transitions"])]
        rows.append(row)
    return _table(header, rows)


def compare_tables(by_task: dict[str, dict[str, dict]], policies: list[str], *, ablation: bool = False) -> str:
    """Side-by-side tables of several policies; ``by_task[task][policy] = summary``."""
    parts = ["# Comparison: " + ", ".join(policies)]
    if ablation:
        parts += ["## Ablation summary (trials with every workflow subtask / every transition successful)",
                  ablation_table(by_task, policies)]
    for task, per in by_task.items():
        entries = [(p, per[p]) for p in policies if p in per]
        if not entries:
            continue
        s0 = entries[0][1]
        parts += [f"## {task}", f"Protocol `{s0.get('protocol')}` ({s0.get('protocol_version')}); workflow: "
                  + ", ".join(pretty(x) for x in s0["stages"]) + ".",
                  "### Per-stage success and transition success (mean ± std over groups)",
                  success_table(task, entries),
                  "### Failure-type distribution (share of failure events)", failure_table(entries),
                  "### Dominant failure per failed trial", failure_table(entries, key="dominant_failure")]
        if any(s["violations"] for _, s in entries):
            parts += ["### Constraint-violation rates (share of monitored steps, all process stages)",
                      violation_table(entries, by_stage=False)]
        q_rows = []
        for p, s in entries:
            for reg, r in s["roughness"].items():
                f = r["final"]
                q_rows.append([p, reg, fmt(r["initial"]["mean"]), f"{fmt(f['mean'])} ± {fmt(f['std'])}",
                               fmt(f["min"]), fmt(f["max"]), pct(r.get("in_band"))])
        if q_rows:
            parts += ["### Roughness at the measurement points (Ra, µm)",
                      _table(["Method", "Region", "Initial mean", "Final mean ± std", "Min", "Max", "In band"], q_rows)]
        if any(s.get("chamfer") for _, s in entries):
            parts += ["### Chamfer widths (mm)", chamfer_table(entries)]
        errs = [(p, len(s["errors"])) for p, s in entries if s["errors"]]
        if errs:
            parts.append("Error rows (counted as failures of every stage they did not finish): "
                         + ", ".join(f"{p} {n}" for p, n in errs) + ".")
    return "\n\n".join(parts) + "\n"
