"""`orbit ablate --ray`: the same sweep as Ray tasks gives the same cells as the serial run.

Needs the optional `cluster` extra (ray); scripts/install.sh installs it, so CI runs this.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

ray = pytest.importorskip("ray", reason="ray is not installed (pip install -e '.[cluster]')")

from interface.orbit.experiments import run_ablation  # noqa: E402

# ORBIT, a variant that reuses ORBIT's e_phi, an evaluation-only row that reads ORBIT's
# checkpoint, and the directional interface (no offline data): every kind of dependency
VARIANTS = ["directional", "orbit", "no_history_encoder", "orbit_greedy"]
SEEDS = [0, 1]
TIMING = {"train_s", "wall_s"}  # wall-clock fields, the only ones allowed to differ


def sweep(out: Path, ray_address: str | None, report=None) -> dict:
    return run_ablation(
        "nav",
        "tiny",
        SEEDS,
        out,
        VARIANTS,
        episodes=6,
        progress=False,
        offline_episodes=3,  # 10 interfaces x 3 episodes: seconds, not minutes
        ray_address=ray_address,
        report=report,
    )


def cells(out: Path) -> dict[str, dict]:
    return {
        f.name: {k: v for k, v in json.loads(f.read_text()).items() if k not in TIMING}
        for f in sorted((out / "cells").glob("*.json"))
    }


@pytest.fixture(scope="module")
def local_ray():
    # on a loaded 2-core machine the raylet can take longer than Ray's default 10 s to register
    os.environ.setdefault("RAY_raylet_start_wait_time_s", "120")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def test_ray_sweep_matches_serial_and_resumes(tmp_path, local_ray):
    import torch

    torch.set_num_threads(1)  # the serial side at the Ray tasks' thread count
    serial = sweep(tmp_path / "serial", None)

    seen = []
    on_ray = sweep(tmp_path / "ray", "auto", report=lambda *a: seen.append(a[:4]))
    assert len(seen) == len(SEEDS) * len(VARIANTS)  # one progress line per row as it finished
    assert sorted((s, v) for _, _, s, v in seen) == sorted((s, v) for s in SEEDS for v in VARIANTS)
    assert [k for k, *_ in seen] == list(range(1, len(seen) + 1))

    a, b = cells(tmp_path / "serial"), cells(tmp_path / "ray")
    assert len(a) == len(SEEDS) * len(VARIANTS)
    assert a == b  # every number of every cell, seed for seed
    assert a["no_history_encoder_seed0.json"]["encoder_shared_with_orbit"] is True
    assert a["orbit_greedy_seed1.json"]["evaluated_checkpoint"] == "orbit_seed1.pt"
    trained = sorted(f"{v}_seed{s}" for s in SEEDS for v in ("orbit", "no_history_encoder"))
    for out in ("serial", "ray"):  # the same checkpoints and loss logs beside the cells
        assert sorted(p.stem for p in (tmp_path / out / "ckpt").iterdir()) == trained
        assert sorted(p.stem for p in (tmp_path / out / "logs").iterdir()) == trained
    strip = {"command", "commands"}

    def table(r: dict) -> dict:
        return {
            v: {k: x for k, x in agg.items() if k != "per_seed"} for v, agg in r["results"].items()
        } | {k: r[k] for k in r if k not in strip | {"results"}}

    assert table(serial) == table(on_ray)

    # resume: a rerun on Ray runs only the cells missing on disk
    ray_cells = tmp_path / "ray" / "cells"
    kept = {f.name: f.stat().st_mtime_ns for f in ray_cells.glob("*.json")}
    (ray_cells / "orbit_greedy_seed1.json").unlink()
    again = []
    sweep(tmp_path / "ray", "auto", report=lambda *a: again.append(a[2:4]))
    assert again == [(1, "orbit_greedy")]
    assert cells(tmp_path / "ray") == a
    rerun = "orbit_greedy_seed1.json"
    assert {f.name: f.stat().st_mtime_ns for f in ray_cells.glob("*.json") if f.name != rerun} == {
        k: t for k, t in kept.items() if k != rerun
    }
