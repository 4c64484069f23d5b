"""Aggregates computed from result rows only.

``summarize(rows, *, task=None, policy=None) -> dict`` turns the rows of one task and one policy
into the ``summary.json`` layout. An error row (the policy or env raised) is an episode like any
other: every stage and transition it did not finish counts as failed, in every rate, and its
unfinished stages are failure events (OTH, flag ``error``); every rate carries ``errors``, the
number of error rows among its episodes.

* ``task, policy, stages`` (the measured workflow), ``success{stage: RATE}``,
  ``transition{stage: RATE}`` (every stage but the first), ``average{success, transition}``,
  ``workflow_success`` (every subtask), ``all_transitions``, ``autonomous_success`` (every subtask
  and transition, no prompt after a failed transition);
* ``failure_types`` (share of failure *events*: each failed subtask and each failed transition),
  ``dominant_failure`` (one category per failed trial: its first failure in workflow order),
  ``failure_events`` (per stage counts of categories and flags), ``prompted`` (per stage);
* ``roughness`` (per region and measurement point), ``chamfer`` (width distribution, when the task
  has chamfers), ``violations`` (per stage and over all process stages), ``process`` (pooled
  commanded/achieved statistics), ``timing``; all over every row, error rows with what they
  recorded before the error;
* ``errors`` (one entry per error row), ``retried`` (rows that ended in an error, or lost their Ray
  actor, before they ran again: their ``earlier_errors``).

``RATE = {"mean", "std", "n", "ci95": [lo, hi], "k", "groups", "errors"}``: ``mean`` is the mean
over groups of each group's rate (the paper's convention), ``std`` the sample standard deviation
(ddof=1) across groups (``None`` with one group), ``n``/``k`` the number of episodes/successes over
all groups, ``ci95`` the Wilson score interval of k/n, ``groups`` the per-group rates, ``errors``
the error rows among the n episodes. The averages over stages count stage-episodes in ``k``/``n``,
but their ``ci95`` treats the episode as the unit (:func:`episode_interval`): the stage outcomes of
one episode are not independent.
Violation rates are fractions of monitored control steps: ``mean`` pooled over all steps,
``std`` across groups, ``n`` steps, ``ci95`` ``None`` (steps of one episode are not independent).

One module, over 400 lines, because it is the one place that defines the ``summary.json`` layout:
every rate, interval and failure table reads the same row fields, and splitting them would spread
one schema over several files.
"""

from __future__ import annotations

import math
from collections import Counter, defaultdict

CATEGORIES = ("STF", "CSF", "PPF", "OTH")
Z95 = 1.959963984540054
SUMMARY_SCHEMA = 1


def wilson(k: int, n: int, z: float = Z95) -> list[float] | None:
    """Wilson score interval [lo, hi] for k successes in n trials (None when n == 0)."""
    if n <= 0:
        return None
    if not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
    return _wilson_p(k / n, n, z)


def _wilson_p(p: float, n: float, z: float = Z95) -> list[float]:
    """Wilson score interval of proportion ``p`` at (possibly effective, non-integer) sample size ``n``."""
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / denom
    lo = 0.0 if p <= 0 else max(0.0, centre - half)      # exact ends at 0/n and n/n (no rounding residue)
    hi = 1.0 if p >= 1 else min(1.0, centre + half)
    return [lo, hi]


def _mean(xs):
    xs = list(xs)
    return sum(xs) / len(xs) if xs else None


def _sample_std(xs):
    xs = list(xs)
    if len(xs) < 2:
        return None
    m = sum(xs) / len(xs)
    return math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1))


def _round(x, d=6):
    return None if x is None else float(f"{x:.{d}g}")


def episode_interval(episodes: list[list[bool]], z: float = Z95) -> list[float] | None:
    """95% interval of the share of successes pooled over several outcomes per episode, with the
    episode as the unit: the Wilson interval at Kish's effective sample size.

    ``p`` is the pooled share; its variance comes from the spread of the episodes' own shares
    (the ratio estimator over clusters); ``n_eff = p (1 - p) / var``, kept between the number of
    episodes (the outcomes of an episode fully dependent) and the number of outcomes (all
    independent). Where the variance is 0 (every outcome alike) ``n_eff`` is the number of
    episodes: nothing in the data shows the outcomes of an episode to be independent.
    """
    episodes = [e for e in episodes if e]
    if not episodes:
        return None
    m, n = len(episodes), sum(len(e) for e in episodes)
    p = sum(sum(e) for e in episodes) / n
    var = 0.0
    if m > 1:
        var = m / (m - 1) * sum((sum(e) - p * len(e)) ** 2 for e in episodes) / (n * n)
    n_eff = p * (1 - p) / var if var > 0 else m
    return _wilson_p(p, min(max(n_eff, m), n), z)


def group_rate(by_group: dict[int, list[bool]], errors: int = 0) -> dict:
    """RATE of boolean outcomes keyed by group (see module docstring); ``errors``: error rows among them."""
    groups = sorted(g for g, v in by_group.items() if v)
    per = [sum(by_group[g]) / len(by_group[g]) for g in groups]
    k = sum(sum(by_group[g]) for g in groups)
    n = sum(len(by_group[g]) for g in groups)
    ci = wilson(k, n)
    return {"mean": _round(_mean(per)), "std": _round(_sample_std(per)), "n": n,
            "ci95": [_round(c) for c in ci] if ci else None, "k": k, "groups": [_round(x) for x in per],
            "errors": errors if n else 0}


def _average_rate(rates: list[dict], by_group_list: list[dict[int, list[bool]]], episodes: list[list[bool]],
                  errors: int = 0) -> dict:
    """Average over stages: mean of stage means; std across groups of each group's stage average;
    k/n over stage-episodes; ``ci95`` from :func:`episode_interval` of the per-episode outcomes."""
    rates = [r for r in rates if r["n"]]
    if not rates:
        return {"mean": None, "std": None, "n": 0, "ci95": None, "k": 0, "groups": [], "errors": 0}
    groups = sorted({g for bg in by_group_list for g, v in bg.items() if v})
    per_group = []
    for g in groups:
        vals = [sum(bg[g]) / len(bg[g]) for bg in by_group_list if bg.get(g)]
        per_group.append(sum(vals) / len(vals))
    k, n = sum(r["k"] for r in rates), sum(r["n"] for r in rates)
    ci = episode_interval(episodes)
    return {"mean": _round(_mean(r["mean"] for r in rates)), "std": _round(_sample_std(per_group)), "n": n,
            "ci95": [_round(c) for c in ci] if ci else None, "k": k, "groups": [_round(x) for x in per_group],
            "errors": errors}


def _shares(counter: Counter) -> dict:
    total = sum(counter.values())
    return {"counts": {c: counter.get(c, 0) for c in CATEGORIES}, "total": total,
            "share": {c: (_round(counter.get(c, 0) / total) if total else None) for c in CATEGORIES}}


def _pool(stats: list[dict]) -> dict:
    """Pool per-episode {n, mean, std, min, max} (population std) into one."""
    stats = [s for s in stats if s and s.get("n")]
    n = sum(s["n"] for s in stats)
    if n == 0:
        return {"n": 0, "mean": None, "std": None, "min": None, "max": None}
    tot = sum(s["n"] * s["mean"] for s in stats)
    sq = sum(s["n"] * (s["std"] ** 2 + s["mean"] ** 2) for s in stats)
    m = tot / n
    return {"n": n, "mean": _round(m), "std": _round(math.sqrt(max(sq / n - m * m, 0.0))),
            "min": _round(min(s["min"] for s in stats)), "max": _round(max(s["max"] for s in stats))}


def quantile(xs: list[float], q: float) -> float:
    """The ``q`` quantile (0..1) of ``xs``, linear between order statistics."""
    xs = sorted(xs)
    pos = q * (len(xs) - 1)
    lo = math.floor(pos)
    hi = min(lo + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (pos - lo)


def _dist(xs: list[float]) -> dict:
    xs = [x for x in xs if x is not None]
    if not xs:
        return {"n": 0, "mean": None, "std": None, "min": None, "p05": None, "p50": None, "p95": None, "max": None}
    m = sum(xs) / len(xs)
    sd = math.sqrt(sum((x - m) ** 2 for x in xs) / len(xs))
    return {"n": len(xs), "mean": _round(m), "std": _round(sd), "min": _round(min(xs)),
            "p05": _round(quantile(xs, 0.05)), "p50": _round(quantile(xs, 0.5)),
            "p95": _round(quantile(xs, 0.95)), "max": _round(max(xs))}


def _single(rows: list[dict], key: str, given):
    vals = {r.get(key) for r in rows}
    if given is not None:
        return given
    if len(vals) > 1:
        raise ValueError(f"rows mix several values of {key!r} ({', '.join(sorted(map(str, vals)))}); summarize one at a time")
    return next(iter(vals)) if vals else None


def _failures(r: dict, stages: list[str]) -> list[dict]:
    """The row's failure events; an error row adds one (OTH, flag ``error``) for every workflow stage
    it did not finish and has no event for (e.g. an error at reset records none)."""
    fails = list(r.get("failures", []))
    if r.get("status") == "ok":
        return fails
    have = {f["stage"] for f in fails if f.get("kind") == "stage"}
    extra = [{"kind": "stage", "stage": s, "category": "OTH", "flags": ["error"], "signals": {}}
             for s in stages if not r.get("success", {}).get(s, False) and s not in have]
    return fails + extra


def summarize(rows: list[dict], *, task: str | None = None, policy: str | None = None) -> dict:
    """The summary of one task x one policy (see module docstring)."""
    if task is not None:
        rows = [r for r in rows if r.get("task") == task]
    task = _single(rows, "task", task)
    policy = _single(rows, "policy", policy)
    workflows = {tuple(r.get("workflow", ())) for r in rows}
    if len(workflows) > 1:
        raise ValueError(f"rows mix workflows {sorted(workflows)}; summarize one workflow at a time")
    stages = list(next(iter(workflows))) if workflows else []
    n_err = sum(r.get("status") != "ok" for r in rows)
    return {
        **_identity(rows, task, policy, stages),
        **_rates(rows, stages, n_err),
        "prompted": {s: sum(r.get("prompt_reason", {}).get(s) == "failed_transition" for r in rows) for s in stages},
        **_failure_counts(rows, stages),
        "roughness": _roughness(rows, stages),
        "chamfer": _chamfer(rows),
        "violations": _violations(rows, stages),
        "process": _process(rows, stages),
        "timing": {"wall_s_total": _round(sum(r.get("wall_s", 0.0) for r in rows)),
                   "wall_s_mean": _round(_mean(r.get("wall_s", 0.0) for r in rows)),
                   "steps_mean": _round(_mean(r.get("steps", 0) for r in rows)),
                   "sim_time_s_mean": _round(_mean(r.get("sim_time_s") or 0.0 for r in rows))},
    }


def _identity(rows: list[dict], task, policy, stages: list[str]) -> dict:
    """The summary's identity fields, episode counts and error list."""
    first = rows[0] if rows else {}
    errors = [r for r in rows if r.get("status") != "ok"]
    return {
        "schema": SUMMARY_SCHEMA,
        "task": task, "policy": policy, "stages": stages,
        "protocol": first.get("protocol"), "protocol_version": first.get("protocol_version"),
        "checkpoint": first.get("checkpoint"), "env_id": first.get("env_id"), "task_version": first.get("task_version"),
        "skipped": first.get("skipped", []),
        "episodes": len(rows), "ok": sum(r.get("status") == "ok" for r in rows),
        "groups": len({int(r["group"]) for r in rows}),
        "errors": [{"group": r["group"], "trial": r["trial"], "seed": r["seed"],
                    **{k: (r.get("error") or {}).get(k) for k in ("where", "type", "message")}} for r in errors],
        "retried": sum(bool(r.get("earlier_errors")) for r in rows),
    }


def _by_group(rows: list[dict], pred) -> dict[int, list[bool]]:
    out: dict[int, list[bool]] = defaultdict(list)
    for r in rows:
        out[int(r["group"])].append(bool(pred(r)))
    return dict(out)


def _succ(r: dict, s: str) -> bool:
    return bool(r.get("success", {}).get(s, False))


def _trans(r: dict, s: str) -> bool:
    return bool(r.get("transition", {}).get(s, False))


def _rates(rows: list[dict], stages: list[str], n_err: int) -> dict:
    """Stage and transition success per stage (over groups), their averages, and the workflow-level rates."""
    succ_bg = {s: _by_group(rows, lambda r, s=s: _succ(r, s)) for s in stages}
    trans_bg = {s: _by_group(rows, lambda r, s=s: _trans(r, s)) for s in stages[1:]}
    success = {s: group_rate(bg, n_err) for s, bg in succ_bg.items()}
    transition = {s: group_rate(bg, n_err) for s, bg in trans_bg.items()}
    succ_ep = [[_succ(r, s) for s in stages] for r in rows]
    trans_ep = [[_trans(r, s) for s in stages[1:]] for r in rows]

    def wf_ok(r):
        return all(_succ(r, s) for s in stages)

    def tr_ok(r):
        return all(_trans(r, s) for s in stages[1:])

    def autonomous(r):
        return wf_ok(r) and tr_ok(r) and not any(v == "failed_transition" for v in r.get("prompt_reason", {}).values())

    return {
        "success": success, "transition": transition,
        "average": {"success": _average_rate(list(success.values()), list(succ_bg.values()), succ_ep, n_err),
                    "transition": _average_rate(list(transition.values()), list(trans_bg.values()), trans_ep, n_err)},
        "workflow_success": group_rate(_by_group(rows, wf_ok), n_err),
        "all_transitions": group_rate(_by_group(rows, tr_ok), n_err) if len(stages) > 1 else None,
        "autonomous_success": group_rate(_by_group(rows, autonomous), n_err),
    }


def _failure_counts(rows: list[dict], stages: list[str]) -> dict:
    """Failure-type shares of all failure events and of each episode's first, and the events per stage."""
    events, dominant = Counter(), Counter()
    per_stage: dict[str, dict] = {s: {"stage": Counter(), "transition": Counter(), "flags": Counter()} for s in stages}
    for r in rows:
        fails = _failures(r, stages)
        for f in fails:
            events[f["category"]] += 1
            ps = per_stage.setdefault(f["stage"], {"stage": Counter(), "transition": Counter(), "flags": Counter()})
            ps[f["kind"]][f["category"]] += 1
            if f["kind"] == "stage":
                ps["flags"].update(f.get("flags", []))
            else:
                ps["flags"][f"transition:{f.get('reason')}"] += 1
        if fails:
            dominant[fails[0]["category"]] += 1
    return {
        "failure_types": _shares(events),
        "dominant_failure": _shares(dominant),
        "failure_events": {s: {"stage": dict(v["stage"]), "transition": dict(v["transition"]),
                               "flags": dict(v["flags"].most_common())} for s, v in per_stage.items()},
    }


def _roughness(rows: list[dict], stages: list[str]) -> dict:
    out = {}
    where = {reg: x.get("stage") for r in rows for reg, x in r.get("ra_points", {}).items()}
    order = {s: i for i, s in enumerate(stages)}
    regions = sorted(where, key=lambda reg: (order.get(where[reg], len(order)), reg))
    for reg in regions:
        recs = [r["ra_points"][reg] for r in rows if reg in r.get("ra_points", {})]
        spec = recs[0]
        target, tol = spec.get("target"), spec.get("log_tolerance")
        npts = max(len(x.get("final") or []) for x in recs)
        points = []
        for i in range(npts):
            fin = [x["final"][i] for x in recs if x.get("final") and len(x["final"]) > i and x["final"][i] is not None]
            ini = [x["initial"][i] for x in recs if x.get("initial") and len(x["initial"]) > i
                   and x["initial"][i] is not None]
            d = _dist(fin)
            p = {"index": i, "initial_mean": _round(_mean(ini)), "final": d}
            if target and tol is not None and fin:
                p["in_band"] = _round(sum(abs(math.log(max(v, 1e-12) / target)) <= tol for v in fin) / len(fin))
            points.append(p)
        fin_all = [v for x in recs for v in (x.get("final") or []) if v is not None]
        ini_all = [v for x in recs for v in (x.get("initial") or []) if v is not None]
        entry = {"stage": spec.get("stage"), "target": target, "log_tolerance": tol, "episodes": len(recs),
                 "points": points, "final": _dist(fin_all), "initial": _dist(ini_all)}
        if target and tol is not None and fin_all:
            errs = [math.log(max(v, 1e-12) / target) for v in fin_all]
            entry["log_error"] = {"min": _round(min(errs)), "max": _round(max(errs))}
            entry["in_band"] = _round(sum(abs(e) <= tol for e in errs) / len(errs))
        out[reg] = entry
    return out


def chamfer_records(rows: list[dict]) -> list[dict]:
    """The rows' ``chamfer`` entries with widths, of episodes that ran the chamfer stage (a
    simplified workflow that skips it leaves no measurement of its own)."""
    return [r["chamfer"] for r in rows if r.get("chamfer") and r["chamfer"].get("stage") and r["chamfer"].get("width_mm")]


def _chamfer(rows: list[dict]) -> dict | None:
    recs = chamfer_records(rows)
    if not recs:
        return None
    n = max(len(x["width_mm"]) for x in recs)
    per_loc = [_dist([x["width_mm"][i] for x in recs if len(x["width_mm"]) > i and x["width_mm"][i] is not None])
               for i in range(n)]
    values = [v for x in recs for v in x["width_mm"] if v is not None]
    spec = recs[0].get("spec") or {}
    band = spec.get("width_band")
    in_band = None
    if isinstance(band, (list, tuple)) and len(band) == 2 and values:
        in_band = _round(sum(band[0] <= v <= band[1] for v in values) / len(values))
    return {"stage": recs[0].get("stage"), "spec": spec, "episodes": len(recs), "width_mm": _dist(values),
            "in_band": in_band, "locations": per_loc,
            "initial_mm": _dist([v for x in recs for v in (x.get("initial") or []) if v is not None])}


def _violations(rows: list[dict], stages: list[str]) -> dict:
    from .runner import VIOLATIONS

    names = VIOLATIONS + ("any",)
    out = {}
    pstages = [s for s in stages if any(s in r.get("process", {}) for r in rows)]
    for label, subset in [(s, [s]) for s in pstages] + ([("all", pstages)] if pstages else []):
        steps_g: dict[int, int] = defaultdict(int)
        viol_g: dict[str, dict[int, int]] = {v: defaultdict(int) for v in names}
        checked = set()
        for r in rows:
            for s in subset:
                p = r.get("process", {}).get(s)
                if not p:
                    continue
                steps_g[int(r["group"])] += p["steps"]
                checked.update(p.get("checked", []))
                for v in names:
                    viol_g[v][int(r["group"])] += p["violations"].get(v, 0)
        total = sum(steps_g.values())
        rates = {}
        for v in names:
            if v != "any" and v not in checked:
                continue
            per = [viol_g[v][g] / steps_g[g] for g in sorted(steps_g) if steps_g[g]]
            rates[v] = {"mean": _round(sum(viol_g[v].values()) / total) if total else None,
                        "std": _round(_sample_std(per)), "n": total, "ci95": None,
                        "k": sum(viol_g[v].values())}
        out[label] = {"steps": total, "rates": rates}
    return out


def _process(rows: list[dict], stages: list[str]) -> dict:
    out = {}
    for s in stages:
        recs = [r["process"][s] for r in rows if s in r.get("process", {})]
        if not recs:
            continue
        out[s] = {"steps": sum(x["steps"] for x in recs),
                  "commanded": {q: _pool([x["commanded"][q] for x in recs]) for q in recs[0]["commanded"]},
                  "achieved": {q: _pool([x["achieved"][q] for x in recs]) for q in recs[0]["achieved"]},
                  "ra_logerr_nominal": _pool([x.get("ra_logerr_nominal") for x in recs])}
    return out
