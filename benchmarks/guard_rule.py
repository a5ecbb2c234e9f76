"""Operating characteristics of the fine-tuning guard's rule (interface/orbit/guard.py).

Episode outcomes are drawn as coin flips (no learning: the rule only sees outcomes), 200 online
episodes a run, `--runs` runs per case:

- false alarms: a constant success rate p, so no policy is worse than another; how often does
  the rule swap back at least once, and freeze?
- detection: p0 for 50 episodes, then p1 (a collapse at episode 50); how often is it caught
  by episode 100 and by 150, and how many episodes after the collapse does the first swap come?

    python benchmarks/guard_rule.py --out results/diagnostics/guard/guard_rule.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from interface.orbit.guard import GuardConfig, PolicyGuard  # noqa: E402


class Outcomes:
    """Stands in for the FineTuner: the guard only snapshots and restores it."""

    def snapshot(self) -> dict:
        return {}

    def restore(self, snap: dict) -> None:
        pass


def run(rates: list[float], cfg: GuardConfig, rng: np.random.Generator) -> PolicyGuard:
    g, t = PolicyGuard(cfg), Outcomes()
    for p in rates:
        g.observe(bool(rng.random() < p), t)
    return g


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--out", default="results/diagnostics/guard/guard_rule.json")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    configs = [
        GuardConfig(),
        GuardConfig(window=20, alpha=0.01),
        GuardConfig(window=30, alpha=0.05),
        GuardConfig(window=40, alpha=0.01),
    ]
    rows = []
    for cfg in configs:
        row: dict = {"config": dataclasses.asdict(cfg), "false_alarm": {}, "detection": {}}
        for p in (0.2, 0.5, 0.8, 0.95):
            gs = [run([p] * 200, cfg, rng) for _ in range(args.runs)]
            row["false_alarm"][str(p)] = {
                "any_swap": float(np.mean([len(g.events) > 0 for g in gs])),
                "frozen": float(np.mean([g.frozen for g in gs])),
            }
        for p0, p1 in ((0.95, 0.6), (0.8, 0.4), (0.6, 0.2), (0.25, 0.03)):
            gs = [run([p0] * 50 + [p1] * 150, cfg, rng) for _ in range(args.runs)]
            first = [next((e.episode for e in g.events if e.episode > 50), None) for g in gs]
            late = [f - 50 for f in first if f is not None]
            row["detection"][f"{p0}->{p1}"] = {
                "caught_by_100": float(np.mean([f is not None and f <= 100 for f in first])),
                "caught_by_150": float(np.mean([f is not None and f <= 150 for f in first])),
                "median_episodes_after_collapse": float(np.median(late)) if late else None,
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
