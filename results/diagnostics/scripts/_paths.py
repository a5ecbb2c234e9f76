"""Where these scripts find the repository and keep their caches.

They were first run on the work machine with that machine's absolute paths written into them
(see ../README.md); now the repository is found from this file's place
and caches go to runs/diag (ORBIT_DIAG_DIR overrides). Run from anywhere:
`python results/diagnostics/scripts/ephi.py 1e-3 8000`.
"""

import os
import pickle
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(REPO))
DIAG = Path(os.environ.get("ORBIT_DIAG_DIR", REPO / "runs" / "diag"))
DIAG.mkdir(parents=True, exist_ok=True)


def nav_seed0():
    """The seed-0 nav offline data every script reads: collect_offline("nav", [simulated user],
    10, 100, 0), 1000 episodes, built once and cached as DIAG/nav_seed0.pkl."""
    cache = DIAG / "nav_seed0.pkl"
    if not cache.exists():
        from interface.orbit.experiments import collect_offline, make_user

        cache.write_bytes(pickle.dumps(collect_offline("nav", [make_user("nav")], 10, 100, 0)))
    return pickle.loads(cache.read_bytes())
