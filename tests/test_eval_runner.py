"""The episode loop: prompting, simplified workflows, constraint monitoring, error rows."""

import math

import pytest

from _eval_fakes import ScriptedEnv, ScriptedPolicy
from srdp_bench.evaluation.metrics import summarize
from srdp_bench.evaluation.protocol import Episode
from srdp_bench.evaluation.runner import evaluate_policy, run_episode, run_episodes

EP = Episode("fake", 0, 0, 7)


def test_failed_transition_is_prompted_once_and_recorded():
    env = ScriptedEnv(transitions={2: 2}, outcomes={1: (False, 3, ("roughness_out_of_band",))})
    pol = ScriptedPolicy()
    r = run_episode(env, pol, EP)
    names = env.stage_names
    assert env.prompt_calls == [2] and pol.prompts == [2]
    assert r["prompted"] == [names[2]] and r["prompt_reason"] == {names[2]: "failed_transition"}
    assert r["transition"] == {names[1]: True, names[2]: False, names[3]: True}
    t = r["transitions"][names[2]]
    assert (t["reason"], t["category"], t["prompted"]) == ("not_started", "STF", True)
    assert r["success"][names[1]] is False and r["stages"][names[1]]["category"] == "PPF"
    assert r["stages"][names[1]]["flags"] == ["roughness_out_of_band"]
    assert [(f["kind"], f["stage"], f["category"]) for f in r["failures"]] == [
        ("stage", names[1], "PPF"), ("transition", names[2], "STF")]
    assert r["terminated"] and r["status"] == "ok" and r["steps"] == 4 * 4 + 1   # the prompt restarts stage 2


def test_without_prompting_nothing_is_prompted():
    env = ScriptedEnv(transitions={2: 1})
    r = run_episode(env, ScriptedPolicy(), EP, prompting=False)
    assert env.prompt_calls == [] and r["prompted"] == []
    assert r["transitions"][env.stage_names[2]]["reason"] == "out_of_order"


def test_simplified_workflow_jumps_over_other_stages():
    env = ScriptedEnv(kinds=("stabilise", "polish", "polish", "grasp"))
    names = env.stage_names
    pol = ScriptedPolicy()
    r = run_episode(env, pol, EP, workflow=[names[0], names[2]])
    assert env.prompt_calls == [2] and pol.prompts == [2]
    assert r["workflow"] == [names[0], names[2]] and r["skipped"] == [names[1], names[3]]
    assert list(r["success"]) == [names[0], names[2]] and list(r["transition"]) == [names[2]]
    assert r["prompt_reason"] == {names[2]: "skip"}
    assert r["steps"] == 8 and not r["terminated"]           # ends once the last workflow stage is judged
    assert set(r["ra_points"]) == {"r2"}                       # the skipped stage's region is not reported
    assert r["ra_points"]["r2"]["initial"] == [3.0] * 4 and r["ra_points"]["r2"]["final"] == [1.02] * 4
    with pytest.raises(ValueError, match="not a stage"):
        run_episode(env, pol, EP, workflow=["nope"])


def test_constraint_violations_of_the_executed_command():
    env = ScriptedEnv(kinds=("polish",), length=6)

    def a(F, v, w=2000.0, on=1.0):
        x = [0.0] * 18
        x[12], x[13], x[14], x[15] = w, v, F, on
        return x
    # step:      0 ok      1 F jump   2 v out of band, v jump  3 spindle off  4 F jump from the off step  5 v too low
    acts = [a(10, 0.04), a(20, 0.04), a(20, 0.1), a(0, 0.04, on=-1), a(10, 0.04), a(10, 0.01)]
    r = run_episode(env, ScriptedPolicy(acts), EP)
    p = r["process"][env.stage_names[0]]
    assert p["steps"] == 5
    assert p["violations"] == {"force_band": 0, "feed_band": 1, "force_rate": 2, "feed_rate": 2,
                               "roughness_band": 1, "any": 4}
    assert p["commanded"]["force"]["mean"] == pytest.approx(14.0) and p["commanded"]["force"]["max"] == 20.0
    assert p["achieved"]["force"]["mean"] == pytest.approx(12.6)
    # nominal law at (F, v) = (10, 0.01): log(Ra/target) = 0.33 * log(0.25)
    assert p["ra_logerr_nominal"]["min"] == pytest.approx(0.33 * math.log(0.25), rel=1e-4)
    s = summarize([r])
    assert s["violations"]["all"]["rates"]["any"]["mean"] == pytest.approx(4 / 5)


def test_raising_policy_gives_error_row_and_the_run_goes_on():
    class Boom(ScriptedPolicy):
        def act(self, obs):
            if self.k == 2 and self.seed_ % 2:
                raise RuntimeError("deliberate failure")
            return super().act(obs)

        def reset(self, seed=None):
            super().reset(seed)
            self.seed_ = seed

    env = ScriptedEnv()
    seen = []
    rows = run_episodes(env, Boom(), [Episode("fake", 0, 0, 1), Episode("fake", 0, 1, 2)], on_row=seen.append)
    assert [r["status"] for r in rows] == ["error", "ok"] and seen == rows
    e = rows[0]["error"]
    assert e["where"] == "policy.act" and e["type"] == "RuntimeError" and e["step"] == 2
    assert any("deliberate failure" in line for line in e["traceback"])
    s = summarize(rows)
    first = s["success"][env.stage_names[0]]
    assert s["ok"] == 1 and s["errors"][0]["seed"] == 1
    assert (first["k"], first["n"], first["errors"]) == (1, 2, 1)       # the error row counts as a failure


def test_sys_exit_in_a_policy_is_an_error_row_and_ctrl_c_stops_the_run():
    """Issue 21 (7): a plugin's sys.exit ended the eval with no row and no message."""
    class Exits(ScriptedPolicy):
        def act(self, obs):
            if self.k == 1:
                raise SystemExit(3)
            return super().act(obs)

    rows = run_episodes(ScriptedEnv(), Exits(), [Episode("fake", 0, 0, 1), Episode("fake", 0, 1, 2)])
    assert [r["status"] for r in rows] == ["error", "error"]
    assert rows[0]["error"]["type"] == "SystemExit" and rows[0]["error"]["where"] == "policy.act"

    class Interrupted(ScriptedPolicy):
        def act(self, obs):
            if self.k == 1 and self.seed_ == 2:
                raise KeyboardInterrupt
            return super().act(obs)

        def reset(self, seed=None):
            super().reset(seed)
            self.seed_ = seed

    seen = []
    with pytest.raises(KeyboardInterrupt):
        run_episodes(ScriptedEnv(), Interrupted(), [Episode("fake", 0, t, t + 1) for t in range(3)], on_row=seen.append)
    assert [r["seed"] for r in seen] == [1]          # the rows written before Ctrl-C stay, nothing after it


def test_chamfer_widths_are_recorded():
    env = ScriptedEnv(kinds=("stabilise", "chamfer"), chamfer=True)
    r = run_episode(env, ScriptedPolicy(), EP)
    assert r["chamfer"]["stage"] == env.stage_names[1] and len(r["chamfer"]["width_mm"]) == 10
    assert r["chamfer"]["width_mm"][0] == pytest.approx(0.45)


def test_evaluate_policy_api():
    env = ScriptedEnv()
    rows = evaluate_policy(ScriptedPolicy(), "fake", [5, 6, 7], env=env, policy_name="scripted")
    assert [(r["group"], r["trial"], r["seed"], r["policy"]) for r in rows] == [
        (0, 0, 5, "scripted"), (0, 1, 6, "scripted"), (0, 2, 7, "scripted")]
    assert not env.closed                           # a caller's env stays open
    s = summarize(rows)
    assert s["stages"] == list(env.stage_names) and s["success"][env.stage_names[0]]["mean"] == 1.0

    class Priv(ScriptedPolicy):
        privileged = True
    with pytest.raises(ValueError, match="privileged"):
        evaluate_policy(Priv(), "coating", [1])


# ---------------------------------------------------------------------------- the real coating env
@pytest.fixture(scope="module")
def coating():
    from srdp_bench.evaluation.runner import make_task_env

    env = make_task_env("coating", max_episode_steps=420)
    yield env
    env.close()


def test_real_env_prompting_after_a_failed_transition(coating):
    from srdp_bench.policies import make_policy

    pol = make_policy("test-hold", coating, "coating")
    (r,) = evaluate_policy(pol, "coating", [907], env=coating, policy_name="test-hold")
    names = coating.unwrapped.stage_names
    # holding still: stabilisation times out (8 s), the square-hole transition is not started
    # within 8 s, the harness prompts its entry state, the episode truncates at 420 steps
    assert r["status"] == "ok" and r["truncated"] and r["steps"] == 420
    assert r["prompt_reason"] == {names[1]: "failed_transition"} and pol.prompts == [1]
    assert r["transitions"][names[1]]["reason"] == "not_started"
    assert r["stages"][names[0]]["done"] and not r["success"][names[0]]
    assert r["stages"][names[2]]["flags"] == ["not_reached"]
    assert r["process"][names[1]]["steps"] == 0                   # spindle never commanded on


def test_real_env_simplified_workflow(coating):
    from srdp_bench.policies import make_policy

    wf = ["auxiliary_stabilisation", "circular_hole_polishing"]
    pol = make_policy("test-hold", coating, "coating")
    (r,) = evaluate_policy(pol, "coating", [908], env=coating, workflow=wf, max_episode_steps=250)
    u = coating.unwrapped
    assert r["skipped"] == ["square_hole_polishing", "vacuum_grasping", "vacuum_cleaning"]
    assert r["prompt_reason"] == {"circular_hole_polishing": "skip"} and pol.prompts == [2]
    assert int(u.tracker.stage[0]) == 2 and bool(u.tracker.prompted[0, 2])
    assert set(r["ra_points"]) == {"circle"}
