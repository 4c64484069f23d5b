"""Aggregation math of the evaluation harness on hand-made rows (no env)."""

import math

import pytest

from srdp_bench.evaluation.metrics import summarize, wilson
from srdp_bench.evaluation.tables import run_tables, success_table

STAGES = ["stab", "polish_a", "clean"]


def row(group, trial, success, transition, failures=(), status="ok", prompt_reason=None, process=None,
        ra=None, chamfer=None, seed=None):
    r = {"task": "t", "policy": "p", "group": group, "trial": trial, "seed": seed or 1000 + 10 * group + trial,
         "status": status, "workflow": STAGES, "success": dict(zip(STAGES, success)),
         "transition": dict(zip(STAGES[1:], transition)), "failures": list(failures),
         "prompt_reason": prompt_reason or {}, "process": process or {}, "ra_points": ra or {}, "steps": 100,
         "wall_s": 1.5, "sim_time_s": 5.0, "error": None if status == "ok" else
         {"where": "policy.act", "type": "RuntimeError", "message": "boom"}}
    if chamfer is not None:
        r["chamfer"] = {"stage": "polish_a", "spec": {}, "initial": None, "width_mm": chamfer}
    return r


def test_wilson_matches_published_values():
    # Newcombe (1998), Statistics in Medicine 17:857, Table I, method 3 (score interval, no correction)
    for k, n, lo, hi in [(81, 263, 0.2553, 0.3662), (15, 148, 0.0624, 0.1605), (0, 20, 0.0, 0.1611),
                         (1, 29, 0.0061, 0.1718)]:
        got = wilson(k, n)
        assert got[0] == pytest.approx(lo, abs=6e-5) and got[1] == pytest.approx(hi, abs=6e-5), (k, n, got)
    assert wilson(0, 0) is None
    with pytest.raises(ValueError):
        wilson(5, 3)


@pytest.mark.parametrize("k,n", [(1, 7), (11, 24), (23, 24), (3, 18)])
def test_wilson_bounds_invert_the_score_test(k, n):
    z = 1.959963984540054
    p_hat = k / n
    for p in wilson(k, n):
        if 0 < p < 1:
            assert abs(p_hat - p) / math.sqrt(p * (1 - p) / n) == pytest.approx(z, rel=1e-9)


def make_rows():
    # stab: groups 8/8, 7/8, 7/8; polish_a: 5/8 each; clean: 8/8, 6/8, 4/8
    # transitions polish_a: 3/8 each; clean: 8/8, 8/8, 0/8
    rows = []
    stab = [[1] * 8, [1] * 7 + [0], [0] + [1] * 7]
    pol = [[1] * 5 + [0] * 3] * 3
    clean = [[1] * 8, [1] * 6 + [0] * 2, [1] * 4 + [0] * 4]
    tr_pol = [[1] * 3 + [0] * 5] * 3
    tr_clean = [[1] * 8, [1] * 8, [0] * 8]
    for g in range(3):
        for t in range(8):
            s = [bool(stab[g][t]), bool(pol[g][t]), bool(clean[g][t])]
            tr = [bool(tr_pol[g][t]), bool(tr_clean[g][t])]
            fails = []
            if not tr[0]:
                fails.append({"kind": "transition", "stage": "polish_a", "category": "STF", "reason": "not_started"})
            for name, ok, cat in zip(STAGES, s, ("CSF", "PPF", "CSF")):
                if not ok:
                    fails.append({"kind": "stage", "stage": name, "category": cat, "flags": ["x"]})
            if not tr[1]:
                fails.append({"kind": "transition", "stage": "clean", "category": "STF", "reason": "out_of_order"})
            rows.append(row(g, t, s, tr, fails))
    return rows


def test_success_mean_is_over_groups_and_std_is_sample_std_across_groups():
    s = summarize(make_rows())
    st = s["success"]["stab"]
    assert st["groups"] == pytest.approx([1.0, 0.875, 0.875])
    assert st["mean"] == pytest.approx(0.916667, abs=1e-6)
    assert st["std"] == pytest.approx(0.0721688, abs=1e-6)   # ddof=1 (the paper's 0.92 ± 0.07)
    assert (st["k"], st["n"]) == (22, 24)
    assert st["ci95"] == pytest.approx(wilson(22, 24), abs=1e-6)
    cl = s["success"]["clean"]
    assert cl["mean"] == pytest.approx(0.75) and cl["std"] == pytest.approx(0.25)
    assert s["success"]["polish_a"]["std"] == pytest.approx(0.0)
    assert list(s["transition"]) == ["polish_a", "clean"]     # no transition into the first stage


def test_transition_rates_and_averages():
    s = summarize(make_rows())
    tp, tc = s["transition"]["polish_a"], s["transition"]["clean"]
    assert tp["mean"] == pytest.approx(0.375) and tp["std"] == pytest.approx(0.0) and (tp["k"], tp["n"]) == (9, 24)
    assert tc["groups"] == pytest.approx([1, 1, 0]) and tc["mean"] == pytest.approx(2 / 3)
    assert tc["std"] == pytest.approx(math.sqrt(1 / 3), abs=1e-6)
    avg = s["average"]["success"]
    assert avg["mean"] == pytest.approx((0.916667 + 0.625 + 0.75) / 3, abs=1e-6)
    # per-group stage averages: g0 (1 + .625 + 1)/3, g1 (.875 + .625 + .75)/3, g2 (.875 + .625 + .5)/3
    per = [(1 + .625 + 1) / 3, (.875 + .625 + .75) / 3, (.875 + .625 + .5) / 3]
    m = sum(per) / 3
    assert avg["std"] == pytest.approx(math.sqrt(sum((x - m) ** 2 for x in per) / 2), abs=1e-6)
    assert (avg["k"], avg["n"]) == (22 + 15 + 18, 72)
    assert s["average"]["transition"]["mean"] == pytest.approx((0.375 + 2 / 3) / 2, abs=1e-6)
    text = success_table("t", [("p", s)])
    assert "0.92 ± 0.07" in text and "0.38 ± 0.00" in text and "| -- |" in text


def test_failure_shares_and_dominant_failure():
    s = summarize(make_rows())
    # events: STF = 15 (polish_a transitions) + 8 (clean transitions in group 2) = 23
    #         CSF = 2 (stab) + 6 (clean: 2 + 4) = 8; PPF = 9 (polish_a)
    f = s["failure_types"]
    assert f["counts"] == {"STF": 23, "CSF": 8, "PPF": 9, "OTH": 0} and f["total"] == 40
    assert f["share"]["STF"] == pytest.approx(23 / 40) and f["share"]["OTH"] == 0
    # dominant = first failure in workflow order of each failed trial
    d = s["dominant_failure"]
    rows = make_rows()
    failed = [r for r in rows if r["failures"]]
    assert d["total"] == len(failed)
    exp = {"STF": 0, "CSF": 0, "PPF": 0, "OTH": 0}
    for r in failed:
        exp[r["failures"][0]["category"]] += 1
    assert d["counts"] == exp
    assert s["failure_events"]["polish_a"]["transition"] == {"STF": 15}
    assert s["failure_events"]["polish_a"]["stage"] == {"PPF": 9}


def test_workflow_rates_prompts_and_error_rows_count_as_failures():
    rows = make_rows()
    rows[0]["prompt_reason"] = {"polish_a": "failed_transition"}
    rows.append(row(0, 8, [True, False, False], [True, False], status="error"))   # raised during polish_a
    s = summarize(rows)
    assert s["episodes"] == 25 and s["ok"] == 24 and len(s["errors"]) == 1
    assert s["errors"][0]["type"] == "RuntimeError"
    assert (s["success"]["stab"]["k"], s["success"]["stab"]["n"]) == (23, 25)          # finished before the error
    assert (s["success"]["polish_a"]["k"], s["success"]["polish_a"]["n"]) == (15, 25)  # not finished: failed
    assert s["success"]["polish_a"]["groups"][0] == pytest.approx(5 / 9)
    assert all(r["errors"] == 1 for r in [*s["success"].values(), *s["transition"].values(), s["workflow_success"],
                                          s["average"]["success"], s["autonomous_success"]])
    # the unfinished stages are failure events (OTH, flag "error")
    assert s["failure_events"]["polish_a"]["flags"]["error"] == 1 and s["failure_events"]["clean"]["flags"]["error"] == 1
    assert s["failure_types"]["counts"]["OTH"] == 2
    assert s["prompted"]["polish_a"] == 1
    wf = [all(r["success"].values()) for r in make_rows()]
    assert s["workflow_success"]["k"] == sum(wf) and s["workflow_success"]["n"] == 25
    tr = [all(r["transition"].values()) for r in make_rows()]
    assert s["all_transitions"]["k"] == sum(tr)
    assert s["autonomous_success"]["k"] == sum(a and b for a, b in zip(wf, tr)) - (1 if wf[0] and tr[0] else 0)
    text = run_tables(s)
    assert "(1 err)" in text and "counted as failures of every stage they did not finish" in text


def test_an_error_row_cannot_raise_a_rate():
    """Issue 21 (1): one error row plus one success read 1.00 when error rows were left out."""
    rows = [row(0, 0, [True] * 3, [True] * 2), row(0, 1, [False] * 3, [False] * 2, status="error")]
    rows[1]["success"], rows[1]["transition"], rows[1]["failures"] = {}, {}, []       # raised at reset
    s = summarize(rows)
    assert s["average"]["success"]["mean"] == pytest.approx(0.5)
    assert s["workflow_success"]["mean"] == pytest.approx(0.5) and s["workflow_success"]["n"] == 2
    assert s["failure_events"]["stab"]["flags"] == {"error": 1}


def _bootstrap(episodes, draws=4000, seed=0):
    import numpy as np

    rng = np.random.default_rng(seed)
    a = np.array(episodes, dtype=float)
    means = a[rng.integers(0, len(a), (draws, len(a)))].mean(axis=(1, 2))
    return np.quantile(means, [0.025, 0.975])


def test_average_interval_treats_the_episode_as_the_unit():
    """Issue 21 (8): 0 of 24 episodes with 5 stages each is [0, 13.8%] (the Wilson interval of 0/24),
    not the [0, 3.1%] of 120 independent stage outcomes."""
    from srdp_bench.evaluation.metrics import episode_interval

    rows = [row(g, t, [False] * 3, [False] * 2) for g in range(3) for t in range(8)]
    s = summarize(rows)
    assert s["average"]["success"]["ci95"] == pytest.approx(wilson(0, 24), abs=1e-6)
    assert s["average"]["success"]["ci95"][1] == pytest.approx(0.138, abs=1e-3)
    # fully dependent stages: the episode count's interval; independent stages: the pooled one
    assert episode_interval([[True] * 3] * 10 + [[False] * 3] * 14) == pytest.approx(wilson(10, 24), abs=1e-9)
    import random
    rnd = random.Random(3)
    indep = [[rnd.random() < 0.4 for _ in range(5)] for _ in range(400)]
    k = sum(map(sum, indep))
    assert episode_interval(indep) == pytest.approx(wilson(k, 2000), abs=0.01)
    # in between, close to a seeded cluster bootstrap over episodes
    mixed = [[rnd.random() < p for _ in range(5)] for p in [rnd.choice([0.1, 0.5, 0.9]) for _ in range(60)]]
    lo, hi = episode_interval(mixed)
    b_lo, b_hi = _bootstrap(mixed)
    assert lo == pytest.approx(b_lo, abs=0.02) and hi == pytest.approx(b_hi, abs=0.02)
    assert hi - lo > (lambda w: w[1] - w[0])(wilson(sum(map(sum, mixed)), 300)) * 1.3


def test_one_group_has_no_std_and_table_shows_plain_means():
    rows = [row(0, t, [True, t == 0, True], [True, True]) for t in range(2)]
    s = summarize(rows)
    assert s["success"]["polish_a"]["std"] is None and s["success"]["polish_a"]["mean"] == 0.5
    text = run_tables(s)
    assert "| 0.50 |" in text and "±" not in text.split("### Counts")[0].split("Metric")[1].split("\n")[2]


def test_violation_rates_pool_steps_and_std_across_groups():
    def proc(steps, fb, any_):
        stat = {"n": steps, "mean": 10.0, "std": 1.0, "min": 8.0, "max": 12.0}
        return {"polish_a": {"steps": steps, "commanded": {"force": stat}, "achieved": {"force": stat},
                             "violations": {"force_band": fb, "feed_band": 0, "force_rate": 0, "feed_rate": 0,
                                            "roughness_band": 0, "any": any_},
                             "checked": ["force_band", "feed_band"]}}
    rows = [row(0, 0, [True] * 3, [True] * 2, process=proc(100, 10, 10)),
            row(1, 0, [True] * 3, [True] * 2, process=proc(300, 0, 30))]
    v = summarize(rows)["violations"]["polish_a"]
    assert v["steps"] == 400
    assert v["rates"]["force_band"]["mean"] == pytest.approx(10 / 400)
    assert v["rates"]["force_band"]["std"] == pytest.approx(math.sqrt(((0.1 - 0.05) ** 2 + (0 - 0.05) ** 2) / 1))
    assert v["rates"]["any"]["mean"] == pytest.approx(40 / 400)
    assert "force_rate" not in v["rates"]          # not checkable for that stage -> not reported as 0
    assert summarize(rows)["violations"]["all"]["steps"] == 400


def test_pooled_process_statistics_equal_direct_statistics():
    a, b = [1.0, 2.0, 3.0], [10.0, 20.0]

    def st(xs):
        m = sum(xs) / len(xs)
        return {"n": len(xs), "mean": m, "std": math.sqrt(sum((x - m) ** 2 for x in xs) / len(xs)),
                "min": min(xs), "max": max(xs)}

    def proc(xs):
        return {"polish_a": {"steps": len(xs), "commanded": {"force": st(xs)}, "achieved": {"force": st(xs)},
                             "violations": {"any": 0}, "checked": []}}
    rows = [row(0, 0, [True] * 3, [True] * 2, process=proc(a)), row(0, 1, [True] * 3, [True] * 2, process=proc(b))]
    pooled = summarize(rows)["process"]["polish_a"]["commanded"]["force"]
    allx = a + b
    direct = st(allx)
    assert pooled["n"] == 5 and pooled["mean"] == pytest.approx(direct["mean"])
    assert pooled["std"] == pytest.approx(direct["std"], rel=1e-5) and pooled["max"] == 20.0


def test_roughness_per_point_and_chamfer_distribution():
    ra1 = {"r": {"stage": "polish_a", "target": 1.0, "log_tolerance": 0.2, "initial": [3.0, 2.0],
                 "final": [1.0, 1.5]}}
    ra2 = {"r": {"stage": "polish_a", "target": 1.0, "log_tolerance": 0.2, "initial": [3.0, 4.0],
                 "final": [1.2, 0.9]}}
    rows = [row(0, 0, [True] * 3, [True] * 2, ra=ra1, chamfer=[0.4, 0.5, 0.6]),
            row(0, 1, [True] * 3, [True] * 2, ra=ra2, chamfer=[0.5, 0.5, 0.8])]
    s = summarize(rows)
    r = s["roughness"]["r"]
    p0, p1 = r["points"]
    assert p0["final"]["mean"] == pytest.approx(1.1) and p0["initial_mean"] == pytest.approx(3.0)
    assert p1["final"]["mean"] == pytest.approx(1.2) and p1["initial_mean"] == pytest.approx(3.0)
    # in band |log(Ra)| <= 0.2: 1.0 yes, 1.2 yes (0.182), 1.5 no, 0.9 yes
    assert p0["in_band"] == 1.0 and p1["in_band"] == 0.5 and r["in_band"] == 0.75
    c = s["chamfer"]
    assert c["width_mm"]["n"] == 6 and c["width_mm"]["mean"] == pytest.approx(3.3 / 6)
    assert c["locations"][2]["mean"] == pytest.approx(0.7) and c["width_mm"]["p50"] == pytest.approx(0.5)
    assert c["in_band"] is None                     # no width band in the spec
    for r in rows:
        r["chamfer"]["spec"] = {"width_band": [0.45, 0.7]}
    assert summarize(rows)["chamfer"]["in_band"] == pytest.approx(4 / 6)   # 0.4 and 0.8 are out
    rows[1]["chamfer"]["stage"] = None          # a simplified workflow skipped the chamfer: no measurement
    assert summarize(rows)["chamfer"]["width_mm"]["n"] == 3
    rows[0]["chamfer"]["stage"] = None
    assert summarize(rows)["chamfer"] is None


def test_mixing_tasks_or_policies_is_refused():
    rows = make_rows()
    rows[3] = dict(rows[3], policy="other")
    with pytest.raises(ValueError, match="mix several values of .policy."):
        summarize(rows)
