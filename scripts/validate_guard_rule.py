"""The guard's rules on recorded gaze, on the validation stream: choose a rule without touching
the episodes a reported number comes from.

For each held-out participant k whose leave-one-out checkpoint exists
(`<loo>/P<k>/pretrained.pt`, made by `orbit recorded --leave-one-out`), fine-tune it online for
200 episodes with the paper's beta4 = 1 under each rule, on the **validation** stream
(interface/streams.py), and score the pretrained and the final weights with `--eval-episodes`
validation episodes on both of k's sessions. One JSON per (person, rule) under `--out`, and a
summary: per rule, the worst drop below the pretrained score and the mean final score.

    python scripts/validate_guard_rule.py --loo results/recorded_loo_cpu_second_rule \
        --out results/diagnostics/guard/validation
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from interface.orbit.experiments import run_recorded  # noqa: E402
from interface.orbit.guard import GuardConfig  # noqa: E402

RULES: dict[str, GuardConfig] = {
    # trend spelled out: its default became True with the fourth rule, which the first two
    # entries are not
    "second rule (sliding windows, stretch test)": GuardConfig(
        windows="sliding", compare="stretch", promote="at_least", trend=False
    ),
    "third rule (blocks, last window and stretch, promoting a significant gain)": GuardConfig(
        windows="blocks", compare="both", promote="better", trend=False
    ),
    "third rule plus a falling-trend test over the blocks (candidate)": GuardConfig(
        windows="blocks", compare="both", promote="better", trend=True
    ),
}
PARTICIPANTS = [0, 1, 2, 3, 4, 5, 6, 7]


def summarise(out: Path) -> dict:
    rows: dict[str, list[dict]] = {}
    for f in sorted(out.glob("P*/*.json")):
        r = json.loads(f.read_text())
        rows.setdefault(r["rule"], []).append(r)
    summary = {}
    for rule, rs in rows.items():
        drops = [r[s]["finetuned"] - r[s]["pretrained"] for r in rs for s in ("default", "other")]
        summary[rule] = {
            "people": sorted(r["participant"] for r in rs),
            "worst_drop_points": round(min(drops), 1),
            "mean_pretrained": round(
                sum(r[s]["pretrained"] for r in rs for s in ("default", "other")) / len(drops), 1
            ),
            "mean_finetuned": round(
                sum(r[s]["finetuned"] for r in rs for s in ("default", "other")) / len(drops), 1
            ),
            "swaps": {r["participant"]: r["swap_episodes"] for r in rs},
        }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--loo", type=Path, required=True)
    ap.add_argument("--people", default="5,0,1,2,3,4,6,7")
    ap.add_argument("--rule", action="append", help="only rules whose name contains this")
    ap.add_argument("--eval-episodes", type=int, default=300)
    ap.add_argument("--out", type=Path, default=Path("results/diagnostics/guard/validation"))
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    args = ap.parse_args()
    from interface.threads import limit_threads

    limit_threads(args.threads)
    rules = {k: v for k, v in RULES.items() if not args.rule or any(o in k for o in args.rule)}
    for k in (int(x) for x in args.people.split(",")):
        ckpt = args.loo / f"P{k}" / "pretrained.pt"
        if not ckpt.is_file():
            print(f"P{k}: no {ckpt}, skipped")
            continue
        for name, cfg in rules.items():
            tag = name.split(" (")[0].replace(" ", "_")
            dst = args.out / f"P{k}" / f"{tag}.json"
            if dst.is_file():
                continue
            work = args.out / f"P{k}" / tag
            res = run_recorded(
                k,
                [p for p in PARTICIPANTS if p != k],
                work,
                scale="cpu",
                pretrained=ckpt,
                beta4=1.0,
                trust_region_form="step_mean",
                stream="validation",
                guard=cfg,
                eval_episodes=args.eval_episodes,
                progress=False,
                command=" ".join(["python", *sys.argv]),
            )
            h = res["target_heldout_session"]
            row = {
                "participant": k,
                "rule": name,
                "config": dataclasses.asdict(cfg),
                "stream": "validation",
                "checkpoint": str(ckpt),
                "default": {
                    "pretrained": 100 * res["orbit_pretrained_target"]["success_rate"],
                    "finetuned": 100 * res["orbit_finetuned_target_eval"]["success_rate"],
                    "directional": 100 * res["directional_target"]["success_rate"],
                },
                "other": {
                    "pretrained": 100 * h["orbit_pretrained"]["success_rate"],
                    "finetuned": 100 * h["orbit_finetuned"]["success_rate"],
                    "directional": 100 * h["directional"]["success_rate"],
                },
                "online": "".join("1" if c["success"] else "0" for c in res["online_curve"]),
                "swap_episodes": [e["episode"] for e in res["guard"]["events"]],
                "promotions": res["guard"]["promotions"],
            }
            dst.write_text(json.dumps(row, indent=2) + "\n")
            shutil.rmtree(work)  # the row above keeps what the choice needs
            print(json.dumps({k2: v for k2, v in row.items() if k2 != "online"}))
    print(json.dumps(summarise(args.out), indent=2))


if __name__ == "__main__":
    main()
