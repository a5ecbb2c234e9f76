"""Where do a trained ORBIT agent's failed episodes end? (validation stream only).

    python scripts/where_orbit_fails.py CKPT --seed K [--greedy] [--episodes 300] [--out FILE]

Rolls the checkpoint out with the PPO simulated user on the validation stream (never the
test stream the tables report) and summarises the failures: by goal, where they end
(positions rounded to 0.1), which actions they take in their last 50 steps and how far the
agent moves in them (a stuck agent moves ~0).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from interface.orbit.agent import OrbitAgent  # noqa: E402
from interface.orbit.experiments import make_user  # noqa: E402
from interface.rollout import rollout  # noqa: E402
from interface.streams import stream_seed  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("ckpt")
    ap.add_argument("--seed", type=int, required=True)
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--greedy", action="store_true")
    ap.add_argument("--out")
    a = ap.parse_args(argv)
    agent = OrbitAgent.load(a.ckpt)
    agent.cfg.greedy = a.greedy
    rng = np.random.default_rng(stream_seed("evaluation", a.seed, "validation"))
    eps = rollout("nav", agent.as_interface(), make_user("nav", "ppo"), a.episodes, rng)
    fails = [e for e in eps if not e.success]
    n_goal = Counter(e.goal for e in eps)
    f_goal = Counter(e.goal for e in fails)
    ends = Counter(tuple(np.round(e.next_states[-1], 1).tolist()) for e in fails)
    moved = [float(np.abs(np.diff(e.next_states[-50:], axis=0)).sum()) for e in fails]
    out = {
        "command": "python scripts/where_orbit_fails.py " + " ".join(argv or sys.argv[1:]),
        "stream": "validation",
        "user": "ppo",
        "greedy": a.greedy,
        "success_rate": float(np.mean([e.success for e in eps])),
        "failures_by_goal": {str(g): f"{f_goal[g]}/{n_goal[g]}" for g in sorted(n_goal)},
        "failure_end_positions_top8": [[list(p), n] for p, n in ends.most_common(8)],
        "failure_last50_actions (0 right, 1 up, 2 left, 3 down)": dict(
            sorted(Counter(int(x) for e in fails for x in e.actions[-50:]).items())
        ),
        "failure_path_length_last50_p10_p50_p90": (
            np.round(np.percentile(moved, [10, 50, 90]), 2).tolist() if moved else None
        ),
    }
    text = json.dumps(out, indent=2)
    print(text)
    if a.out:
        Path(a.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
