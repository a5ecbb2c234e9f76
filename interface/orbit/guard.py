"""A guard on online fine-tuning: keep the last policy that did well, swap back on a collapse.

Fine-tuning (Alg. 1) publishes new acting weights after every episode, so no single policy
acts more than one episode. The guard therefore judges *stretches* of policies by their online
successes, and keeps one snapshot, the champion: the whole fine-tuning state (every network and
optimiser moment) at the end of the best window so far. The rule, applied after every online
episode, before that episode's update:

1. The outcome joins the current window (at most `window` episodes). The window is emptied
   whenever a judgement is made on it (the start's record, a promotion, a swap and, with
   `windows = "blocks"`, the default, every full window's test), so every window holds only
   episodes played after the last judgement: the online episodes are judged in consecutive
   blocks of `window`, each once. (`"sliding"`, the second rule: once full, the window is
   judged after every episode, so a promotion could pick the luckiest of many overlapping
   windows of a declining run: results/recorded_loo_cpu_second_rule, P5.)
2. The first champion is the state fine-tuning starts from (the pretrained agent). Its record
   (`start_record = "pretrained"`, the default) is the successes of the first `window`
   episodes, played by those starting weights with no gradient step between them, so the bar
   is the pretrained policy's own rate. (`"online"`: the first full window of fine-tuned
   episodes sets it, the first rule; a collapse inside that window lowers the bar it sets,
   which is what the leave-one-out of results/recorded_loo_first_guard showed.)
3. Once the window is full: if it is significantly above the champion's record (`promote =
   "better"`, the default: the one-sided test below, mirrored, p < alpha), the current state
   becomes the champion and the window's count its record ("promote"). (`"at_least"`, the
   second rule: a window with at least the record's successes; on a plateau or a decline
   that hands the champion to whichever state had a lucky window.)
4. Otherwise one-sided Fisher exact tests compare what was played since the last promotion or
   swap with the champion's record (out of `window`); p < alpha restores the champion ("swap
   back"): the next episode acts with the champion's weights exactly, and this episode's
   gradient steps are skipped (they would start from the collapsed state). `compare =
   "both"`, the default, tests the *stretch* (every episode since then) and the last full
   window, and takes the smaller p. A long stretch resolves what one window cannot (against a
   record of 9/30, 4/30 after is p = 0.10, 20/150 after p = 0.03); the last window catches a
   fall the stretch's earlier, better episodes dilute (record 17/40, then 16/40 and 8/40: the
   stretch 24/80 is p = 0.12, the last window p = 0.026). (`"stretch"`: the stretch only, the
   second rule; `"window"`: the last window only, the first.)
   With `trend`, the default (the fourth rule), a one-sided Cochran-Armitage test for a
   falling rate over the record's block and the blocks judged since joins them, once two
   blocks follow the record: a slow decline of a few points a block, which neither of the
   other tests resolves (record 14/40, then 11, 11, 9, 7: the last block p = 0.063, the
   stretch p = 0.107, the trend p = 0.034). (`trend = False`: the third rule.)
5. After `max_swaps` swaps in a row with no promotion between them the guard also stops
   fine-tuning ("freeze"; episodes still join the buffer): the champion acts from then on. The
   default, 1, freezes at the first swap: with the pretrained weights as the first champion,
   a collapse that fine-tuning produced once it produces again from the same state.

Why this form: a swap is a claim that the policy got worse, so it needs evidence against the
noise of a few dozen episodes' success rate (Fisher's test is exact for small counts). What it
cannot see: drops smaller than the test resolves (a record of 24/30 swaps for 17/30, not 18/30,
at alpha 0.05 after one window; the stretch narrows this as it grows) and a decline of a few
points spread over too few blocks for the trend test. Because the record is the best window so
far, a swap also happens by chance on a plateau (the champion is then as good as the current
policy, so it costs progress, not success; testing two statistics swaps a little more often on
a plateau than one, and promoting only a significant gain a little less).
benchmarks/guard_rule.py measures both on simulated outcomes; the defaults (window 40, alpha
0.05, freeze at the first swap, blocks, both tests, promoting a significant gain, the trend
test) were chosen there (results/diagnostics/guard; on the validation stream of recorded gaze,
scripts/validate_guard_rule.py, three people do not separate the second and third rules; the
fourth differs from the third on one of them, P4, whose slow decline it swaps back at episode
200).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict, dataclass, field
from typing import Any


@dataclass
class GuardConfig:
    """The guard's rule (module docstring)."""

    window: int = 40
    """Online episodes per judged window (the champion's record and the current window)."""
    alpha: float = 0.05
    """Level of the one-sided Fisher exact test that triggers a swap back."""
    max_swaps: int = 1
    """Swaps back in a row (no promotion between) after which fine-tuning is frozen (1: the
    first swap back freezes; chosen on benchmarks/guard_rule.py's simulations)."""
    start_record: str = "pretrained"
    """"pretrained": the first `window` episodes act with the starting weights, untuned, and
    set the first record; "online": the first full window of fine-tuned episodes does."""
    compare: str = "both"
    """"both": test the stretch and the last full window against the record (the smaller p);
    "stretch": every episode since the last promotion or swap (at least the last window);
    "window": the last window only."""
    promote: str = "better"
    """"at_least": a full window with at least the record's successes becomes the champion;
    "better": only one significantly above the record (the same one-sided test at alpha)."""
    windows: str = "blocks"
    """"sliding": once full, the window is judged after every episode (the last `window`
    episodes), so a promotion can pick the luckiest of many overlapping windows; "blocks":
    each run of `window` episodes is judged once and the window is then emptied (the stretch
    goes on), so every promoted record is one block's count, not a maximum over many."""

    trend: bool = True
    """Also test for a falling trend over the blocks judged since the last promotion or swap,
    the record's block first (`trend_one_sided_p`; with `windows = "blocks"` only, once two
    blocks follow the record); its p joins rule 4's minimum (the fourth rule; False: the
    third)."""

    def __post_init__(self) -> None:
        if self.window < 2:
            raise ValueError(f"guard window must be >= 2 episodes, got {self.window}")
        if not 0.0 < self.alpha < 1.0:
            raise ValueError(f"guard alpha must lie in (0, 1), got {self.alpha}")
        if self.max_swaps < 1:
            raise ValueError(f"guard max_swaps must be >= 1, got {self.max_swaps}")
        if self.start_record not in ("pretrained", "online"):
            raise ValueError(
                f"guard start_record must be 'pretrained' or 'online', got {self.start_record!r}"
            )
        if self.compare not in ("stretch", "window", "both"):
            raise ValueError(
                f"guard compare must be 'stretch', 'window' or 'both', got {self.compare!r}"
            )
        if self.promote not in ("at_least", "better"):
            raise ValueError(f"guard promote must be 'at_least' or 'better', got {self.promote!r}")
        if self.windows not in ("sliding", "blocks"):
            raise ValueError(f"guard windows must be 'sliding' or 'blocks', got {self.windows!r}")


def fisher_one_sided_p(k_now: int, n_now: int, k_ref: int, n_ref: int) -> float:
    """P(X <= k_now) for X ~ Hypergeometric: of the k_now + k_ref successes in n_now + n_ref
    episodes, how many fall among the n_now current ones if both rates were equal. Small
    values say the current rate is below the reference one."""
    total, succ = n_now + n_ref, k_now + k_ref
    denom = math.comb(total, n_now)
    lo = max(0, succ - n_ref)
    return (
        sum(math.comb(succ, x) * math.comb(total - succ, n_now - x) for x in range(lo, k_now + 1))
        / denom
    )


def trend_one_sided_p(successes: list[int], n: int) -> float:
    """Cochran-Armitage test for a trend in proportions over equally sized blocks (n episodes
    each, scores 0, 1, 2, ... in order), one-sided for a *falling* rate: the normal
    approximation's P(Z <= z). 1.0 when every block has the same pooled rate of 0 or 1."""
    k = len(successes)
    p = sum(successes) / (n * k)
    mean_t = (k - 1) / 2.0
    stat = sum((t - mean_t) * s for t, s in enumerate(successes))
    var = p * (1.0 - p) * n * sum((t - mean_t) ** 2 for t in range(k))
    if var <= 0.0:
        return 1.0
    z = stat / math.sqrt(var)
    return 0.5 * (1.0 + math.erf(z / math.sqrt(2.0)))


@dataclass
class GuardEvent:
    """One swap back (or freeze) of the guard, as logged to the store."""

    kind: str
    """"swap_back" or "freeze" (a swap back that also stops fine-tuning)."""
    episode: int
    """Online episodes seen when it happened (1-based: the episode just finished)."""
    window_successes: int
    window_episodes: int
    """The tested episodes: the last window, or the stretch since the last promotion / swap."""
    champion_successes: int
    champion_episodes: int
    p_value: float
    champion_episode: int
    """Online episodes seen when the restored champion was promoted (0: the starting state)."""
    consecutive_swaps: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class PolicyGuard:
    """The guard's state: champion snapshot and record, sliding window, counters.

    `observe` is called by FineTuner.update with each finished episode's outcome; `snapshot`
    and `restore` are the FineTuner's (whole fine-tuning state)."""

    cfg: GuardConfig = field(default_factory=GuardConfig)
    champion: dict | None = None
    """FineTuner.snapshot() of the champion (None until the first observe)."""
    champion_successes: int | None = None
    """Its record: successes in its window (None until the first window is full)."""
    champion_episode: int = 0
    window: deque = field(default_factory=deque)
    stretch_successes: int = 0
    stretch_episodes: int = 0
    """Successes / episodes since the last promotion or swap (after the first record)."""
    blocks: list[int] = field(default_factory=list)
    """Successes of each block judged since the last promotion or swap (for `cfg.trend`)."""
    seen: int = 0
    promotions: int = 0
    swaps: int = 0
    consecutive_swaps: int = 0
    frozen: bool = False
    events: list[GuardEvent] = field(default_factory=list)

    @property
    def recording_start(self) -> bool:
        """True while the first record is played by the starting weights (no gradient step)."""
        return self.cfg.start_record == "pretrained" and self.champion_successes is None

    def skips_steps(self, event: GuardEvent | None) -> bool:
        """Whether the episode just observed (whose `observe` returned `event`) takes no gradient
        step: a swap back just happened, fine-tuning is frozen, or the start's record is still
        being played by the starting weights."""
        return event is not None or self.frozen or self.recording_start

    def observe(self, success: bool, tuner: Any) -> GuardEvent | None:
        """Apply the rule to one outcome; restores the champion into `tuner` on a swap."""
        if self.champion is None:  # rule 2: start from the state fine-tuning starts from
            self.champion = tuner.snapshot()
        self.seen += 1
        self.window.append(bool(success))
        while len(self.window) > self.cfg.window:
            self.window.popleft()
        if self.frozen:
            return None
        if self.champion_successes is not None:
            self.stretch_successes += bool(success)
            self.stretch_episodes += 1
        if len(self.window) < self.cfg.window:
            return None
        k_now, n = sum(self.window), self.cfg.window
        if self.champion_successes is None:  # the first full window is the start's record
            self.champion_successes = k_now
            self.window.clear()  # judge what follows on its own episodes only
            return None
        if (  # rule 3
            fisher_one_sided_p(self.champion_successes, n, k_now, n) < self.cfg.alpha
            if self.cfg.promote == "better"
            else k_now >= self.champion_successes
        ):
            self.champion = tuner.snapshot()
            self.champion_successes, self.champion_episode = k_now, self.seen
            self.promotions += 1
            self.consecutive_swaps = 0
            self.stretch_successes = self.stretch_episodes = 0
            self.blocks = []
            self.window.clear()
            return None
        # rule 4: the last window, the stretch (the last window while no longer), or both
        tests = [(k_now, n)]
        if self.cfg.compare != "window" and self.stretch_episodes > n:
            stretch = (self.stretch_successes, self.stretch_episodes)
            tests = [stretch] if self.cfg.compare == "stretch" else [stretch, (k_now, n)]
        p, k_test, n_test = min(
            (fisher_one_sided_p(k, m, self.champion_successes, n), k, m) for k, m in tests
        )
        if self.cfg.trend and self.cfg.windows == "blocks":
            self.blocks.append(k_now)
            if len(self.blocks) >= 2:  # the record's block, then these
                p_trend = trend_one_sided_p([self.champion_successes, *self.blocks], n)
                if p_trend < p:
                    p, k_test, n_test = p_trend, sum(self.blocks), n * len(self.blocks)
        if p >= self.cfg.alpha:
            if self.cfg.windows == "blocks":
                self.window.clear()  # this block is judged; the next one starts empty
            return None
        self.swaps += 1  # rule 4 (and 5)
        self.consecutive_swaps += 1
        self.frozen = self.consecutive_swaps >= self.cfg.max_swaps
        tuner.restore(self.champion)
        event = GuardEvent(
            kind="freeze" if self.frozen else "swap_back",
            episode=self.seen,
            window_successes=k_test,
            window_episodes=n_test,
            champion_successes=self.champion_successes,
            champion_episodes=n,
            p_value=p,
            champion_episode=self.champion_episode,
            consecutive_swaps=self.consecutive_swaps,
        )
        self.window.clear()
        self.stretch_successes = self.stretch_episodes = 0
        self.blocks = []
        self.events.append(event)
        return event

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to go on after a restart (torch.save-able; weights_only loads it)."""
        return {
            "cfg": asdict(self.cfg),
            "champion": self.champion,
            "champion_successes": self.champion_successes,
            "champion_episode": self.champion_episode,
            "window": [bool(x) for x in self.window],
            "stretch_successes": self.stretch_successes,
            "stretch_episodes": self.stretch_episodes,
            "blocks": list(self.blocks),
            "seen": self.seen,
            "promotions": self.promotions,
            "swaps": self.swaps,
            "consecutive_swaps": self.consecutive_swaps,
            "frozen": self.frozen,
            "events": [e.to_dict() for e in self.events],
        }

    @classmethod
    def from_state_dict(cls, sd: dict[str, Any]) -> PolicyGuard:
        # saved before `windows` existed: those guards judged sliding windows; before `trend`:
        # they tested no trend
        old = {"windows": "sliding"} if "windows" not in sd["cfg"] else {"trend": False}
        g = cls(GuardConfig(**{**old, **sd["cfg"]}))
        for k in (
            "champion",
            "champion_successes",
            "champion_episode",
            "seen",
            "promotions",
            "swaps",
            "consecutive_swaps",
            "frozen",
        ):
            setattr(g, k, sd[k])
        g.window = deque(bool(x) for x in sd["window"])
        # saved before the stretch existed: it starts empty (the last window is tested)
        g.stretch_successes = int(sd.get("stretch_successes", 0))
        g.stretch_episodes = int(sd.get("stretch_episodes", 0))
        g.blocks = [int(x) for x in sd.get("blocks", [])]  # saved before the trend test: none
        g.events = [GuardEvent(**e) for e in sd["events"]]
        return g

    def status(self) -> dict[str, Any]:
        """What the experimenter page and the monitor show (JSON-able, no weights)."""
        n = len(self.window)
        return {
            "window": self.cfg.window,
            "alpha": self.cfg.alpha,
            "episodes_seen": self.seen,
            "window_successes": sum(self.window),
            "window_episodes": n,
            "recording_start": self.recording_start,
            "stretch_successes": self.stretch_successes,
            "stretch_episodes": self.stretch_episodes,
            "champion_successes": self.champion_successes,
            "champion_episode": self.champion_episode,
            "promotions": self.promotions,
            "swaps": self.swaps,
            "frozen": self.frozen,
            "last_event": self.events[-1].to_dict() if self.events else None,
        }
