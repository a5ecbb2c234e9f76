"""What another guard rule would have done on a finished leave-one-out, from its outcomes alone.

    python scripts/replay_guard_rule.py --loo results/recorded_loo_cpu_centered \
        --out results/recorded_loo_cpu_centered/fourth_rule_replay

The guard (interface/orbit/guard.py) reads nothing but each online episode's success, so until
a rule's first swap back the run it guards is the run that was recorded, episode for episode.
For each person this replays the recorded `online_curve` through the rule the run used
(`--ran`, default the third rule: it must reproduce the recorded events, or the replay stops
with an error) and through `--rule` (default the fourth). Where the new rule's first event
comes first and is a freeze back to the starting state (champion episode 0), the weights at the
end are the pretrained ones, which the run scored on the same evaluation episodes. That score
is then the new rule's result. Any other divergence is marked "not replayable" (it would need a
new run).

A replay is only as good as the choice of rule behind it. If the rule was designed after these
outcomes had been seen, the replay shows what it does and is no evidence for choosing it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from interface.orbit.guard import GuardConfig, PolicyGuard  # noqa: E402

RULES = {"third": GuardConfig(trend=False), "fourth": GuardConfig(trend=True)}


class OutcomesOnly:
    def snapshot(self) -> dict:
        return {}

    def restore(self, snap: dict) -> None:
        pass


def first_event(outcomes: list[bool], cfg: GuardConfig) -> dict | None:
    g, t = PolicyGuard(cfg), OutcomesOnly()
    for x in outcomes:
        ev = g.observe(x, t)
        if ev is not None:
            return ev.to_dict()
    return None


def replay_person(rec: dict, ran: GuardConfig, rule: GuardConfig) -> dict:
    outcomes = [bool(c["success"]) for c in rec["online_curve"]]
    recorded = rec["guard"]["events"]
    got = first_event(outcomes, ran)
    want = recorded[0] if recorded else None
    if (got and got["episode"], got and got["kind"]) != (
        want and want["episode"],
        want and want["kind"],
    ):
        raise SystemExit(
            f"{rec['target_participant']}: replaying the rule the run used gives {got}, the run "
            f"logged {want}: the replay does not reproduce it"
        )
    new = first_event(outcomes, rule)
    same = (new and new["episode"]) == (got and got["episode"])
    sessions = {
        "fine-tuned on": (rec["orbit_pretrained_target"], rec["orbit_finetuned_target_eval"]),
    }
    held = rec.get("target_heldout_session")
    if held:
        sessions["other"] = (held["orbit_pretrained"], held["orbit_finetuned"])
    row = {
        "person": rec["target_participant"],
        "blocks_of_40": [sum(outcomes[i : i + 40]) for i in range(0, len(outcomes), 40)],
        "ran_first_event": got,
        "rule_first_event": new,
    }
    for name, (pre, fin) in sessions.items():
        if same:
            after, how = fin["success_rate"], "as recorded"
        elif (
            new is not None
            and new["kind"] == "freeze"
            and new["champion_episode"] == 0
            and (got is None or new["episode"] < got["episode"])
        ):
            after, how = pre["success_rate"], "frozen on the pretrained weights"
        else:
            after, how = None, "not replayable"
        row[name] = {
            "pretrained": pre["success_rate"],
            "recorded_finetuned": fin["success_rate"],
            "rule_finetuned": after,
            "how": how,
        }
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--loo", type=Path, required=True)
    ap.add_argument("--ran", default="third", choices=sorted(RULES))
    ap.add_argument("--rule", default="fourth", choices=sorted(RULES))
    ap.add_argument("--out", type=Path, required=True, help="writes OUT.json and OUT.md")
    a = ap.parse_args(argv)
    rows = [
        replay_person(json.loads(p.read_text()), RULES[a.ran], RULES[a.rule])
        for p in sorted(a.loo.glob("P*/recorded.json"))
    ]
    res = {
        "command": "python scripts/replay_guard_rule.py " + " ".join(argv or sys.argv[1:]),
        "loo": str(a.loo),
        "ran": a.ran,
        "rule": a.rule,
        "rows": rows,
    }
    a.out.with_suffix(".json").write_text(json.dumps(res, indent=2) + "\n")

    def pct(x: float | None) -> str:
        return "-" if x is None else f"{100 * x:.1f}"

    lines = [
        f"# The {a.rule} guard rule replayed on {a.loo} (which ran the {a.ran})",
        "",
        f"`{res['command']}`",
        "",
        "| person | blocks of 40 | session | pretrained | "
        f"{a.ran} rule, as run | {a.rule} rule | how |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        for s in ("fine-tuned on", "other"):
            if s in r:
                c = r[s]
                delta = (
                    ""
                    if c["rule_finetuned"] is None
                    else (f" ({100 * (c['rule_finetuned'] - c['pretrained']):+.1f})")
                )
                lines.append(
                    f"| {'P' + str(r['person']) if s == 'fine-tuned on' else ''} | "
                    f"{' / '.join(map(str, r['blocks_of_40'])) if s == 'fine-tuned on' else ''}"
                    f" | {s} | {pct(c['pretrained'])} | {pct(c['recorded_finetuned'])} | "
                    f"{pct(c['rule_finetuned'])}{delta} | {c['how']} |"
                )
    for col in ("recorded_finetuned", "rule_finetuned"):
        vals = [r[s][col] for r in rows for s in ("fine-tuned on", "other") if s in r]
        res[f"mean_{col}"] = None if None in vals else sum(vals) / len(vals)
    lines.append(
        f"| **mean** | | both | | {pct(res['mean_recorded_finetuned'])} | "
        f"{pct(res['mean_rule_finetuned'])} | |"
    )
    a.out.with_suffix(".json").write_text(json.dumps(res, indent=2) + "\n")
    a.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
