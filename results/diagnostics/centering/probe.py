"""Validation-stream probe: ORBIT pretrained on 7 X2T people, scored on the 8th, raw vs centred.

    python results/diagnostics/centering/probe.py K OUT_DIR    (from the repo root; K = 5, 0)

Raw: the second-rule leave-one-out checkpoint of person K (same scale, preset, seed).
Centred: pretrained here on the seven others with `center=True`. 500 validation episodes each.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from interface.orbit import OrbitAgent, make_config
from interface.orbit.experiments import collect_offline, evaluate_interface, recorded_overrides
from interface.orbit.pretrain import pretrain
from interface.threads import limit_threads
from interface.users.factory import make_user


def success(agent: OrbitAgent, p: int, session: str, center: bool) -> float:
    u = make_user("nav", "recorded", p, session=session, center=center)
    return evaluate_interface("nav", agent.as_interface(), u, 500, 0, "validation")["success_rate"]


def main() -> None:
    limit_threads(1)
    p, out = int(sys.argv[1]), Path(sys.argv[2])
    out.mkdir(parents=True, exist_ok=True)
    res: dict = {"target": p, "stream": "validation", "scale": "cpu", "preset": "paper", "seed": 0}
    raw = OrbitAgent.load(f"results/recorded_loo_cpu_second_rule/P{p}/pretrained.pt")
    for s in ("default", "offline"):
        res[f"raw_{s}"] = success(raw, p, s, False)
    t0 = time.time()
    users = [
        make_user("nav", "recorded", q, session="offline", center=True) for q in range(8) if q != p
    ]
    data = collect_offline("nav", users, 12, 100, 0)
    cfg = make_config("nav", "orbit", "cpu", "paper", **recorded_overrides(None, True))
    agent = pretrain(data, cfg, 0, progress=False)
    agent.save(out / f"P{p}_centered.pt")
    res["pretrain_s"] = time.time() - t0
    for s in ("default", "offline"):
        res[f"centered_{s}"] = success(agent, p, s, True)
    (out / f"P{p}.json").write_text(json.dumps(res, indent=2))
    print(res)


if __name__ == "__main__":
    main()
