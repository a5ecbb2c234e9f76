"""The fine-tuning guard (interface/orbit/guard.py): its test statistic, its rule on a scripted
collapse with real fine-tuning, and its events in the store, the live trainer and the API.

The collapse: a low-noise scripted user whose commands flip meaning (intended velocity
negated) for a stretch of episodes and then return. The agent (tests/fixtures/guard_nav_agent.pt,
95 % with this user, 0 % with the flipped one) is fine-tuned with a large learning rate, so the
flipped episodes also damage it; the guard must swap back to the policy it kept from before
the flip and keep it.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from flippable_user import GUARD_AGENT, flippable_user

from interface.orbit.agent import OrbitAgent
from interface.orbit.experiments import collect_offline
from interface.orbit.finetune import FineTuner
from interface.orbit.guard import (
    GuardConfig,
    PolicyGuard,
    fisher_one_sided_p,
    trend_one_sided_p,
)
from interface.rollout import rollout

SECOND = dict(windows="sliding", promote="at_least")
"""The second rule's windows and promotion (sliding, at least the record), which the tests of
the stretch, of promotion and of the two-swap collapse were written for."""
GUARD = GuardConfig(window=8, alpha=0.01, max_swaps=2, compare="stretch", **SECOND)


@pytest.fixture(scope="module")
def agent_and_offline():
    agent = OrbitAgent.load(GUARD_AGENT)
    user, _ = flippable_user()
    return agent, collect_offline("nav", [user], 1, 16, 0)


def same_weights(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


# ------------------------------------------------------------------ the test statistic
def test_fisher_one_sided_p_by_hand():
    # 0/3 now vs 3/3 before: of C(6,3) = 20 ways to place the 3 successes, one puts none in
    # the current window -> 1/20
    assert fisher_one_sided_p(0, 3, 3, 3) == pytest.approx(1 / 20)
    # 1/4 vs 3/4: P(X <= 1) with 4 successes among 8, 4 drawn = (C(4,0)C(4,4) + C(4,1)C(4,3))
    # / C(8,4) = (1 + 16) / 70
    assert fisher_one_sided_p(1, 4, 3, 4) == pytest.approx(17 / 70)
    assert fisher_one_sided_p(5, 5, 0, 5) == pytest.approx(1.0)  # not below at all
    # the docstring's resolution claims: 30 episodes a side, alpha 0.01
    assert fisher_one_sided_p(14, 30, 24, 30) < 0.01 < fisher_one_sided_p(15, 30, 24, 30)
    assert fisher_one_sided_p(0, 30, 6, 30) > 0.01


# ------------------------------------------------------------------ the rule, real fine-tuning
def run_scripted_collapse(agent, offline, guard: GuardConfig | None):
    """12 normal episodes, 16 with flipped commands, 10 normal again (at most 80 steps each, to
    keep the test short); returns the tuner, each episode's success, and the acting weights
    after every update."""
    user, intent = flippable_user()
    cfg = dataclasses.replace(agent.cfg, finetune_lr=3e-3, finetune_n=3, finetune_m=3, beta4=0.0)
    torch.manual_seed(0)  # dropout draws from torch's global generator: same for both runs
    tuner = FineTuner(agent, offline, cfg, seed=0, guard=guard)
    live = OrbitAgent.from_checkpoint(agent.checkpoint()).as_interface()
    rng = np.random.default_rng(7)
    successes, published = [], []
    for k in range(38):
        intent.flipped = 12 <= k < 28
        ep = rollout("nav", live, user, 1, rng, domain_kw={"max_steps": 80})[0]
        tuner.update(ep)
        live.load_policy_state_dict(tuner.policy_state_dict())
        successes.append(bool(ep.success))
        published.append(tuner.policy_state_dict())
    return tuner, successes, published


def test_guard_swaps_back_on_a_scripted_collapse_and_keeps_the_better_policy(agent_and_offline):
    agent, offline = agent_and_offline
    tuner, succ, published = run_scripted_collapse(agent, offline, GUARD)
    g = tuner.guard
    assert sum(succ[:12]) >= 9, succ  # the agent works for this user ...
    assert sum(succ[12:28]) <= 2, succ  # ... and not while the commands mean the opposite
    # two swaps back, both during the flipped stretch; the second freezes fine-tuning
    assert [e.kind for e in g.events] == ["swap_back", "freeze"], g.events
    first, second = g.events
    assert 12 < first.episode <= 12 + GUARD.window and first.champion_episode <= 12
    assert first.p_value < GUARD.alpha and first.champion_successes >= GUARD.window - 1
    assert second.episode == first.episode + GUARD.window
    # after the first swap the acting weights are the champion's exactly
    champion_policy = {
        k: v for k, v in g.champion["agent"].items() if k in published[first.episode - 1]
    }
    assert same_weights(published[first.episode - 1], champion_policy)
    # frozen: the champion keeps acting, unchanged, to the end (no gradient step any more)
    assert all(same_weights(p, champion_policy) for p in published[second.episode - 1 :])
    assert g.frozen
    # the policy it keeps is the better one by the evidence: the champion (the pretrained
    # weights, whose record is nearly all successes) against the stretch that triggered the
    # swap (the episodes since the record, most of them flipped) ...
    assert first.window_episodes >= GUARD.window
    assert first.window_successes / first.window_episodes < 0.5
    assert first.champion_successes / first.champion_episodes > 0.8
    # ... and back to normal commands, it succeeds again
    assert sum(succ[28:]) >= 7, succ[28:]


def test_the_default_rule_freezes_on_the_pretrained_policy_through_a_scripted_collapse(
    agent_and_offline,
):
    # The rule as it ships (blocks, both tests, a promotion only on a significant gain, freeze
    # at the first swap), with a window the test can afford. The flip starts inside the second
    # block; the first block judged wholly on flipped episodes is far below the record.
    agent, offline = agent_and_offline
    rule = GuardConfig(window=8, alpha=0.01)
    assert (rule.windows, rule.compare, rule.promote, rule.max_swaps) == (
        "blocks",
        "both",
        "better",
        1,
    )
    tuner, succ, published = run_scripted_collapse(agent, offline, rule)
    g = tuner.guard
    assert sum(succ[:12]) >= 9 and sum(succ[12:28]) <= 2, succ
    assert [e.kind for e in g.events] == ["freeze"], g.events
    ev = g.events[0]
    assert 12 < ev.episode <= 12 + 2 * rule.window and ev.episode % rule.window == 0
    assert ev.champion_episode == 0 and g.promotions == 0  # the pretrained weights are kept
    assert ev.p_value < rule.alpha and ev.window_successes / ev.window_episodes < 0.5
    pretrained = agent.policy_state_dict()
    assert all(same_weights(p, pretrained) for p in published[ev.episode - 1 :])
    assert sum(succ[28:]) >= 7, succ[28:]  # back to normal commands, it succeeds again


def test_guard_does_not_swap_while_fine_tuning_holds(agent_and_offline):
    agent, offline = agent_and_offline
    user, _ = flippable_user()
    cfg = dataclasses.replace(agent.cfg, finetune_n=2, finetune_m=2)
    tuner = FineTuner(agent, offline, cfg, seed=0, guard=GUARD)
    live = agent.as_interface()
    rng = np.random.default_rng(3)
    for _ in range(20):
        ep = rollout("nav", live, user, 1, rng, domain_kw={"max_steps": 80})[0]
        tuner.update(ep)
        live.load_policy_state_dict(tuner.policy_state_dict())
    g = tuner.guard
    assert g.events == [] and not g.frozen and g.promotions > 0, g.status()
    assert g.champion_successes is not None and g.champion_episode > GUARD.window


def test_guard_state_round_trips_through_torch_save(agent_and_offline, tmp_path):
    agent, offline = agent_and_offline
    tuner, _, _ = run_scripted_collapse(agent, offline, GUARD)
    path = tmp_path / "guard.pt"
    torch.save(tuner.guard.state_dict(), path)
    back = PolicyGuard.from_state_dict(torch.load(path, weights_only=True))
    assert back.status() == tuner.guard.status()
    assert same_weights(back.champion["agent"], tuner.guard.champion["agent"])
    assert [e.to_dict() for e in back.events] == [e.to_dict() for e in tuner.guard.events]


def test_the_start_record_is_played_by_the_pretrained_weights_untuned(agent_and_offline):
    agent, offline = agent_and_offline
    tuner, succ, published = run_scripted_collapse(agent, offline, GUARD)
    start = agent.policy_state_dict()
    # the first `window` episodes publish the starting weights exactly (no gradient step) ...
    assert all(same_weights(p, start) for p in published[: GUARD.window - 1])
    # ... the update after the record is the first to change them
    assert not same_weights(published[GUARD.window], start)
    # their successes are the first record; the champion from the pretrained state
    assert tuner.guard.events[0].champion_episode == 0
    assert tuner.guard.events[0].champion_successes == sum(succ[: GUARD.window])


class OutcomesOnly:
    """The guard's rule alone: snapshot/restore of a tuner with no weights."""

    def snapshot(self) -> dict:
        return {}

    def restore(self, snap: dict) -> None:
        pass


def feed(guard: PolicyGuard, outcomes: list[bool]) -> None:
    t = OutcomesOnly()
    for s in outcomes:
        guard.observe(s, t)


def test_the_stretch_catches_a_low_rate_drop_one_window_cannot():
    # record 9/30 (pretrained); then 150 episodes at 4 in 30 (13 %), spread evenly so that no
    # window reaches the record. One window: 4/30 vs 9/30, p = 0.10, never below 0.05. The
    # stretch: 20/150 vs 9/30, p = 0.028.
    record = [True] * 9 + [False] * 21
    low = ([True] + [False] * 6 + [True] + [False] * 7) * 10  # 20 of 150, 4 per 30
    assert fisher_one_sided_p(4, 30, 9, 30) > 0.05 > fisher_one_sided_p(20, 150, 9, 30)
    by_window = PolicyGuard(GuardConfig(window=30, compare="window", max_swaps=5, **SECOND))
    feed(by_window, record + low)
    assert by_window.events == [] and by_window.champion_successes == 9
    by_stretch = PolicyGuard(GuardConfig(window=30, compare="stretch", **SECOND))
    feed(by_stretch, record + low)
    assert [e.kind for e in by_stretch.events] == ["freeze"], by_stretch.events
    ev = by_stretch.events[0]
    assert ev.p_value < 0.05 and ev.champion_successes == 9 and ev.champion_episode == 0
    assert ev.window_episodes > 30 and ev.window_successes / ev.window_episodes < 9 / 30
    assert by_stretch.frozen


def test_a_promotion_is_judged_on_episodes_after_the_record_only():
    # The first rule's sliding window promoted the first tuned state on the record's own
    # episodes; now the window restarts after the record, so 30 failures after a 9/30 record
    # promote nothing.
    g = PolicyGuard(GuardConfig(window=30, max_swaps=5, **SECOND, compare="stretch"))
    feed(g, [True] * 9 + [False] * 21 + [False] * 30)
    assert g.promotions == 0 and g.champion_episode == 0 and g.swaps == 1


def test_promoting_on_evidence_needs_a_window_significantly_above_the_record():
    record = [True] * 9 + [False] * 21  # 9/30
    level = [True] * 9 + [False] * 21  # 9/30 again: "at_least" promotes, "better" does not
    better = [True] * 20 + [False] * 10
    assert fisher_one_sided_p(9, 30, 20, 30) < 0.05
    at_least = PolicyGuard(GuardConfig(window=30, compare="stretch", **SECOND))
    feed(at_least, record + level)
    assert at_least.promotions == 1 and at_least.champion_episode == 60
    on_evidence = PolicyGuard(
        GuardConfig(window=30, compare="stretch", windows="sliding", promote="better")
    )
    feed(on_evidence, record + level)
    assert on_evidence.promotions == 0 and on_evidence.champion_successes == 9
    feed(on_evidence, better)  # the window slides into it: promoted once it is significant
    k = on_evidence.champion_successes
    assert on_evidence.promotions == 1 and fisher_one_sided_p(9, 30, k, 30) < 0.05
    assert fisher_one_sided_p(9, 30, k - 1, 30) >= 0.05  # ... and not a window earlier
    assert on_evidence.events == []


def test_blocks_judge_each_window_once_so_a_lucky_overlap_promotes_nothing():
    # record 5/10; then two blocks of 4/10 and 1/10, whose successes sit at the seam: the
    # sliding window over episodes 16-25 holds 5 and promotes; judged as blocks, neither does.
    record = [True] * 5 + [False] * 5
    blocks = [False] * 5 + [True] * 4 + [False] + [True] + [False] * 9
    sliding = PolicyGuard(GuardConfig(window=10, compare="stretch", **SECOND))
    feed(sliding, record + blocks)
    assert sliding.promotions == 1 and sliding.champion_successes == 5
    judged_once = PolicyGuard(  # no trend test: 5, 4, 1 of 10 is a falling trend (p = 0.03)
        GuardConfig(window=10, compare="stretch", windows="blocks", promote="at_least", trend=False)
    )
    feed(judged_once, record + blocks)
    assert judged_once.promotions == 0 and judged_once.champion_episode == 0
    assert judged_once.stretch_episodes == 20 and judged_once.stretch_successes == 5


def test_testing_both_swaps_when_the_last_window_falls_though_the_stretch_is_diluted():
    # The leave-one-out's shape (results/recorded_loo_cpu_second_rule, P5): record 17/40,
    # then blocks of 16/40 and 8/40. The stretch, 24/80, is p = 0.12; the last block alone,
    # 8/40, is p = 0.026.
    assert fisher_one_sided_p(24, 80, 17, 40) > 0.05 > fisher_one_sided_p(8, 40, 17, 40)
    outcomes = [True] * 17 + [False] * 23 + [True] * 16 + [False] * 24 + [True] * 8 + [False] * 32
    cfg = dict(window=40, windows="blocks", promote="better", trend=False)  # the third rule
    stretch_only = PolicyGuard(GuardConfig(compare="stretch", **cfg))
    feed(stretch_only, outcomes)
    assert stretch_only.events == [] and stretch_only.stretch_episodes == 80
    both = PolicyGuard(GuardConfig(compare="both", **cfg))
    feed(both, outcomes)
    assert [e.kind for e in both.events] == ["freeze"] and both.events[0].episode == 120
    ev = both.events[0]
    assert (ev.window_successes, ev.window_episodes) == (8, 40) and ev.champion_episode == 0


def test_the_trend_test_by_hand():
    # Cochran-Armitage, scores 0, 1, 2 for blocks 6/10, 5/10, 1/10: pooled p = 12/30 = 0.4;
    # T = sum (t - 1) s_t = -6 + 0 + 1 = -5; Var = p (1 - p) n sum (t - 1)^2 = 0.24 * 10 * 2
    # = 4.8; z = -5 / sqrt(4.8) = -2.282, P(Z <= z) = 0.01124
    assert trend_one_sided_p([6, 5, 1], 10) == pytest.approx(0.011243, abs=1e-5)
    assert trend_one_sided_p([1, 5, 6], 10) == pytest.approx(1 - 0.011243, abs=1e-5)
    assert trend_one_sided_p([4, 4, 4], 10) == pytest.approx(0.5)
    assert trend_one_sided_p([0, 0, 0], 10) == 1.0  # no variance: no evidence
    # the centred leave-one-out's P5 (test stream, so it chose nothing): record 14/40, then
    # blocks of 11, 11, 9, 7; neither the last block (p = 0.063) nor the stretch (38/160,
    # p = 0.107) is below 0.05, the trend over all five is
    assert trend_one_sided_p([14, 11, 11, 9, 7], 40) < 0.05 < trend_one_sided_p([14, 11, 11, 9], 40)


def test_the_trend_test_swaps_on_a_slow_decline_the_other_tests_do_not_resolve():
    def block(k: int) -> list[bool]:
        return [True] * k + [False] * (40 - k)

    outcomes = block(14) + block(11) + block(11) + block(9) + block(7)
    cfg = dict(window=40, windows="blocks", promote="better", compare="both")
    third = PolicyGuard(GuardConfig(trend=False, **cfg))
    feed(third, outcomes)
    assert third.events == [] and third.stretch_episodes == 160
    trend = PolicyGuard(GuardConfig(trend=True, **cfg))
    feed(trend, outcomes)
    assert [e.kind for e in trend.events] == ["freeze"] and trend.events[0].episode == 200
    ev = trend.events[0]
    assert (ev.window_successes, ev.window_episodes) == (38, 160) and ev.p_value < 0.05
    assert trend.blocks == []  # emptied by the swap
    # the blocks since the last judgement survive a restart
    half = PolicyGuard(GuardConfig(trend=True, **cfg))
    feed(half, outcomes[:120])
    again = PolicyGuard.from_state_dict(half.state_dict())
    assert again.blocks == half.blocks == [11, 11]
    feed(again, outcomes[120:])
    assert [e.episode for e in again.events] == [200]


def test_guard_config_is_checked():
    for bad in (
        dict(window=1),
        dict(alpha=0.0),
        dict(alpha=1.0),
        dict(max_swaps=0),
        dict(start_record="best"),
        dict(compare="all"),
        dict(promote="always"),
        dict(windows="tumbling"),
    ):
        with pytest.raises(ValueError):
            GuardConfig(**bad)
    assert not math.isnan(fisher_one_sided_p(0, 2, 0, 2))


def test_replaying_a_rule_on_a_finished_leave_one_out(tmp_path):
    """scripts/replay_guard_rule.py on the committed centred leave-one-out: the third rule,
    replayed on the recorded outcomes, reproduces the events the run logged (P4 at 80, P7 at
    160, nobody else), and the fourth freezes P5 at episode 200, so P5 ends on the pretrained
    weights, whose scores the run measured."""
    import importlib.util
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location(
        "replay_guard_rule", root / "scripts" / "replay_guard_rule.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "replay"
    loo = root / "results" / "recorded_loo_cpu_centered"
    assert mod.main(["--loo", str(loo), "--out", str(out)]) == 0
    rows = {r["person"]: r for r in json.loads(out.with_suffix(".json").read_text())["rows"]}
    ran = {k: (r["ran_first_event"] or {}).get("episode") for k, r in rows.items()}
    assert ran == {0: None, 1: None, 2: None, 3: None, 4: 80, 5: None, 6: None, 7: 160}
    p5 = rows[5]
    assert p5["rule_first_event"]["episode"] == 200 and p5["rule_first_event"]["kind"] == "freeze"
    for s in ("fine-tuned on", "other"):
        assert p5[s]["rule_finetuned"] == p5[s]["pretrained"]
        assert p5[s]["how"] == "frozen on the pretrained weights"
    assert all(rows[k]["fine-tuned on"]["how"] == "as recorded" for k in rows if k != 5)
