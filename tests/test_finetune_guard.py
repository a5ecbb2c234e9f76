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
import math

import numpy as np
import pytest
import torch
from flippable_user import GUARD_AGENT, flippable_user

from interface.orbit.agent import OrbitAgent
from interface.orbit.experiments import collect_offline
from interface.orbit.finetune import FineTuner
from interface.orbit.guard import GuardConfig, PolicyGuard, fisher_one_sided_p
from interface.rollout import rollout

GUARD = GuardConfig(window=8, alpha=0.01, max_swaps=2)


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
    by_window = PolicyGuard(GuardConfig(window=30, compare="window", max_swaps=5))
    feed(by_window, record + low)
    assert by_window.events == [] and by_window.champion_successes == 9
    by_stretch = PolicyGuard(GuardConfig(window=30, compare="stretch"))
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
    g = PolicyGuard(GuardConfig(window=30, max_swaps=5))
    feed(g, [True] * 9 + [False] * 21 + [False] * 30)
    assert g.promotions == 0 and g.champion_episode == 0 and g.swaps == 1


def test_promoting_on_evidence_needs_a_window_significantly_above_the_record():
    record = [True] * 9 + [False] * 21  # 9/30
    level = [True] * 9 + [False] * 21  # 9/30 again: "at_least" promotes, "better" does not
    better = [True] * 20 + [False] * 10
    assert fisher_one_sided_p(9, 30, 20, 30) < 0.05
    at_least = PolicyGuard(GuardConfig(window=30))
    feed(at_least, record + level)
    assert at_least.promotions == 1 and at_least.champion_episode == 60
    on_evidence = PolicyGuard(GuardConfig(window=30, promote="better"))
    feed(on_evidence, record + level)
    assert on_evidence.promotions == 0 and on_evidence.champion_successes == 9
    feed(on_evidence, better)  # the window slides into it: promoted once it is significant
    k = on_evidence.champion_successes
    assert on_evidence.promotions == 1 and fisher_one_sided_p(9, 30, k, 30) < 0.05
    assert fisher_one_sided_p(9, 30, k - 1, 30) >= 0.05  # ... and not a window earlier
    assert on_evidence.events == []


def test_guard_config_is_checked():
    for bad in (
        dict(window=1),
        dict(alpha=0.0),
        dict(alpha=1.0),
        dict(max_swaps=0),
        dict(start_record="best"),
        dict(compare="all"),
        dict(promote="always"),
    ):
        with pytest.raises(ValueError):
            GuardConfig(**bad)
    assert not math.isnan(fisher_one_sided_p(0, 2, 0, 2))
