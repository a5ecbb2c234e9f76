"""Operating characteristics of the fine-tuning guard's rule (interface/orbit/guard.py).

No learning is involved: the rule only sees outcomes, so each run is a coin flip per episode
whose success rate is a function of how many gradient updates the acting weights have had
(`curve(k)`). The guard's snapshot/restore act on that count exactly as on real weights: a swap
back resets it to the champion's, an untuned episode (the start's record, a frozen guard, the
episode of a swap) does not advance it. 200 online episodes a run, `--runs` runs a case:

- plateau: a constant rate, so no policy is worse than another: how often does the rule swap
  back, and freeze (a false alarm costs progress, not success);
- gain: fine-tuning helps (rate climbs over 60 updates): is the gain kept at the end?
- collapse: the rate falls right after fine-tuning starts (the leave-one-out's shape,
  results/recorded_loo_first_guard) or after 50 updates: is it caught, and where does it end?
- slow decline: a few points over 100 updates;
- random walk: every update moves the rate a little (one walk per run), so states differ and a
  champion picked on a lucky window can be worse than its record.

Windows restart after each judgement (the record, a promotion, a swap); with `windows =
"sliding"` a full window is otherwise judged again after every episode, with `"blocks"` (the
third rule) each block of `window` episodes once. Every rule sees the same random draws
(numpy seed 0, reset per rule), so the rules are compared on the same runs. Per case: the
share of runs with a swap back, frozen, the mean success rate of the weights acting at the end
(episode 200) against the rate fine-tuning started from, and the share of runs that end more
than 5 points below the start (issue 14's bar).

    python benchmarks/guard_rule.py --out results/diagnostics/guard/guard_rule.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from interface.orbit.guard import GuardConfig, PolicyGuard  # noqa: E402

Curve = Callable[[int], float]


class CountingTuner:
    """Stands in for the FineTuner: its 'weights' are the number of updates they have had."""

    def __init__(self) -> None:
        self.updates = 0

    def snapshot(self) -> dict:
        return {"updates": self.updates}

    def restore(self, snap: dict) -> None:
        self.updates = snap["updates"]


def run(curve: Curve, cfg: GuardConfig | None, rng: np.random.Generator, episodes: int = 200):
    """One run; returns (guard or None, success rate of the weights acting after the last
    episode)."""
    g, t = (PolicyGuard(cfg) if cfg is not None else None), CountingTuner()
    for _ in range(episodes):
        success = bool(rng.random() < curve(t.updates))
        if g is None:
            t.updates += 1
            continue
        event = g.observe(success, t)
        if not g.skips_steps(event):
            t.updates += 1  # FineTuner.update's gradient steps
    return g, curve(t.updates)


def ramp(p0: float, p1: float, start: int, length: int) -> Curve:
    """p0 until `start` updates, then linearly to p1 over `length` updates, then p1."""
    return lambda k: p0 + (p1 - p0) * min(max(k - start, 0) / max(length, 1), 1.0)


def random_walk(p0: float, drift: float, sd: float, rng: np.random.Generator) -> Curve:
    """Each update moves the rate by a normal step (mean `drift`, sd `sd`), clipped to
    [0.01, 0.99]: states differ from their neighbours, so a champion picked on a lucky window
    can be worse than its record said (one walk per run)."""
    steps = np.clip(p0 + np.cumsum(rng.normal(drift, sd, 400)), 0.01, 0.99)
    return lambda k: p0 if k == 0 else float(steps[min(k, 399) - 1])


def fixed(curve: Curve) -> Callable[[np.random.Generator], Curve]:
    return lambda rng: curve


CASES: dict[str, tuple[float, Callable[[np.random.Generator], Curve]]] = {
    # name: (rate fine-tuning starts from, curve for one run)
    "plateau 0.2": (0.2, fixed(ramp(0.2, 0.2, 0, 1))),
    "plateau 0.5": (0.5, fixed(ramp(0.5, 0.5, 0, 1))),
    "plateau 0.8": (0.8, fixed(ramp(0.8, 0.8, 0, 1))),
    "plateau 0.95": (0.95, fixed(ramp(0.95, 0.95, 0, 1))),
    "gain 0.3->0.9": (0.3, fixed(ramp(0.3, 0.9, 0, 60))),
    "gain 0.25->0.5": (0.25, fixed(ramp(0.25, 0.5, 0, 60))),
    "collapse at once 0.35->0.15": (0.35, fixed(ramp(0.35, 0.15, 0, 5))),
    "collapse at once 0.4->0.1": (0.4, fixed(ramp(0.4, 0.1, 0, 5))),
    "collapse at once 0.8->0.4": (0.8, fixed(ramp(0.8, 0.4, 0, 5))),
    "collapse after 50 0.95->0.6": (0.95, fixed(ramp(0.95, 0.6, 50, 1))),
    "collapse after 50 0.6->0.2": (0.6, fixed(ramp(0.6, 0.2, 50, 1))),
    "collapse after 50 0.25->0.03": (0.25, fixed(ramp(0.25, 0.03, 50, 1))),
    "slow decline 0.31->0.21": (0.31, fixed(ramp(0.31, 0.21, 0, 100))),
    "random walk from 0.3, drift -0.001, sd 0.02": (
        0.3,
        lambda rng: random_walk(0.3, -0.001, 0.02, rng),
    ),
    "random walk from 0.5, no drift, sd 0.02": (0.5, lambda rng: random_walk(0.5, 0.0, 0.02, rng)),
    # gradual declines over the whole run: the shape of the leave-one-outs' unswapped drops
    # (results/recorded_loo: 0.46 -> 0.32 online; results/recorded_loo_cpu_second_rule, P5:
    # 0.42 -> 0.32 online, 46 -> 19 % evaluated)
    "gradual decline 0.45->0.2 over 150": (0.45, fixed(ramp(0.45, 0.2, 0, 150))),
    "gradual decline 0.95->0.75 over 150": (0.95, fixed(ramp(0.95, 0.75, 0, 150))),
    "random walk from 0.45, drift -0.002, sd 0.02": (
        0.45,
        lambda rng: random_walk(0.45, -0.002, 0.02, rng),
    ),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--out", default="results/diagnostics/guard/guard_rule.json")
    ap.add_argument("--only", action="append", help="run only rules whose name contains this")
    args = ap.parse_args()

    def rule(**kw) -> GuardConfig:  # every field spelled out, so a change of default shows
        base = dict(window=40, alpha=0.05, max_swaps=1, start_record="pretrained")
        base.update(compare="stretch", promote="at_least", windows="sliding", trend=False)
        return GuardConfig(**{**base, **kw})

    rules: dict[str, GuardConfig | None] = {
        "unguarded": None,
        "first rule: online record, window test, alpha 0.01, freeze at the 2nd swap": rule(
            window=30, start_record="online", compare="window", alpha=0.01, max_swaps=2
        ),
        "pretrained record, window test, alpha 0.01, 2nd swap": rule(
            window=30, compare="window", alpha=0.01, max_swaps=2
        ),
        "pretrained record, stretch test, alpha 0.01, 2nd swap": rule(
            window=30, alpha=0.01, max_swaps=2
        ),
        "pretrained record, stretch test, alpha 0.05, 2nd swap": rule(window=30, max_swaps=2),
        "pretrained record, stretch test, alpha 0.01, 1st swap": rule(window=30, alpha=0.01),
        "second rule: pretrained record, stretch test, alpha 0.05, 1st swap, window 40": rule(),
        "second rule, promoting only a window significantly above the record": rule(
            promote="better"
        ),
        "second rule with window 20": rule(window=20),
        "second rule with window 30": rule(window=30),
        "second rule, windows judged in blocks": rule(windows="blocks"),
        "second rule, testing the last window and the stretch": rule(compare="both"),
        "second rule, blocks and both tests": rule(windows="blocks", compare="both"),
        "third rule: blocks, both tests, promoting only a significant gain": rule(
            windows="blocks", compare="both", promote="better"
        ),
        "fourth rule (default): the third plus a falling-trend test over the blocks": rule(
            windows="blocks", compare="both", promote="better", trend=True
        ),
    }
    if args.only:
        rules = {k: v for k, v in rules.items() if any(o in k for o in args.only)}
    rows = []
    for name, cfg in rules.items():
        rng = np.random.default_rng(0)  # the same draws for every rule: paired comparisons
        row: dict = {"rule": name, "config": dataclasses.asdict(cfg) if cfg else None, "cases": {}}
        for case, (p_start, make_curve) in CASES.items():
            res = [run(make_curve(rng), cfg, rng) for _ in range(args.runs)]
            end = np.array([r[1] for r in res])
            row["cases"][case] = {
                "start": p_start,
                "end_mean": round(float(end.mean()), 4),
                "end_below_start_by_5": float(np.mean(end < p_start - 0.05)),
                "any_swap": float(np.mean([g is not None and len(g.events) > 0 for g, _ in res])),
                "frozen": float(np.mean([g is not None and g.frozen for g, _ in res])),
            }
        rows.append(row)
        print(json.dumps(row))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    res = {"command": " ".join(["python", *sys.argv]), "runs": args.runs, "rows": rows}
    out.write_text(json.dumps(res, indent=2) + "\n")
    print(f"-> {out}")


if __name__ == "__main__":
    main()
