"""An ablation sweep's cells as Ray tasks (`orbit ablate --ray ADDRESS`).

Ray is an optional extra (`pip install -e ".[cluster]"`); nothing else imports this module.

Each (variant, seed) cell is one task running experiments.ablation_cell, the function the
serial sweep calls, so a cell gives the same numbers wherever it runs. What the serial loop
gets from running cells in order is kept as task dependencies:
- a seed's offline dataset is collected once, by its own task, and handed to every cell of
  that seed that trains (Ray's object store carries it to the nodes);
- cells that read ORBIT's checkpoint of the same seed (the evaluation-only rows, and the
  variants that share ORBIT's trained e_phi) wait for ORBIT's task when it is part of this
  run, as they would have run after it.

Workers write checkpoints and loss logs into out/ckpt and out/logs themselves, so on a
cluster `out` must be one folder every node sees at the same path (NFS or the like); the
driver writes the cell files and the table as rows finish.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from interface.orbit.experiments import (
    OFFLINE_INTERFACES,
    ablation_cell,
    collect_offline,
    make_user,
)
from interface.orbit.variants import VARIANTS

READS_ORBIT_CHECKPOINT = tuple(
    name for name, v in VARIANTS.items() if v.greedy is not None or v.shares_orbit_encoder
)
"""Cells that read ORBIT's checkpoint of their seed when it exists."""

NO_OFFLINE_DATA = tuple(name for name, v in VARIANTS.items() if not v.trains)
"""Cells that never read the offline dataset."""


def _set_threads(threads: int) -> None:

    from interface.threads import limit_threads

    limit_threads(max(1, threads))


def _collect_task(domain: str, user_kind: str, seed: int, episodes_per: int, threads: int):
    """The seed's offline dataset, exactly as ablation_cell would collect it."""
    _set_threads(threads)
    user = make_user(domain, user_kind, 0)
    return collect_offline(domain, [user], OFFLINE_INTERFACES[domain], episodes_per, seed)


def _cell_task(
    variant: str, seed: int, kwargs: dict, threads: int, data=None, *after_orbit
) -> dict:
    """One cell on a worker. `after_orbit` is ORBIT's result of the same seed (its only use is
    to make Ray run this task after ORBIT's)."""
    _set_threads(threads)
    out = Path(kwargs["ckpt_dir"]).parent
    if not (out / "cells").is_dir():
        raise FileNotFoundError(
            f"{out} does not exist on this node: with workers on other machines, --out must be "
            "a folder shared by every node, at the same path (docs/deploy.md)"
        )
    datasets = {} if data is None else {seed: writable(data)}
    return ablation_cell(variant, seed=seed, datasets=datasets, **kwargs)


def writable(data):
    """The dataset with its own copy of every array Ray handed over read-only (objects from the
    object store are zero-copy views; torch.as_tensor would share them, and warns)."""
    import dataclasses

    import numpy as np

    copies = {
        f.name: np.array(v)
        for f in dataclasses.fields(data)
        if isinstance(v := getattr(data, f.name), np.ndarray) and not v.flags.writeable
    }
    return dataclasses.replace(data, **copies)


def connect(address: str) -> None:
    """Join Ray: "auto" = the Ray this process already started, else a running cluster;
    "local" = start one on this machine; anything else is a cluster address."""
    import ray

    if ray.is_initialized():
        return
    ray.init(address=None if address == "local" else address)


def run_cells_on_ray(
    plan: list[tuple[int, str]],
    kwargs: dict,
    address: str,
    threads: int,
    finished: Callable[[int, int, str, dict], None],
) -> None:
    """Submit every (seed, variant) of `plan` (in serial order) and call finished(k, seed,
    variant, cell) on this process as each completes. Cells that fail do not stop the others;
    their errors are raised together at the end."""
    import ray

    connect(address)
    kwargs = dict(kwargs)
    for key in ("log_dir", "ckpt_dir"):  # workers may start in another folder
        kwargs[key] = Path(kwargs[key]).resolve()
    kwargs["progress"] = False  # task output goes to the driver's log: no progress bars
    collect = ray.remote(num_cpus=threads)(_collect_task)
    gpus = 1 if str(kwargs.get("device", "cpu")).startswith("cuda") else 0
    cell = ray.remote(num_cpus=threads, num_gpus=gpus)(_cell_task)

    datasets: dict[int, ray.ObjectRef] = {}
    orbit: dict[int, ray.ObjectRef] = {}
    pending: dict[ray.ObjectRef, tuple[int, str]] = {}
    for seed, variant in plan:
        data = None
        if variant not in NO_OFFLINE_DATA:
            if seed not in datasets:
                datasets[seed] = collect.remote(
                    kwargs["domain"], kwargs["user_kind"], seed, kwargs["offline_episodes"], threads
                )
            data = datasets[seed]
        after = [orbit[seed]] if variant in READS_ORBIT_CHECKPOINT and seed in orbit else []
        ref = cell.remote(variant, seed, kwargs, threads, data, *after)
        if variant == "orbit":
            orbit[seed] = ref
        pending[ref] = (seed, variant)

    failures: list[str] = []
    done_count = 0
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        for ref in ready:
            seed, variant = pending.pop(ref)
            try:
                result = ray.get(ref)
            except Exception as e:  # report every failed cell, keep the others running
                failures.append(f"{variant} seed {seed}: {e}")
                continue
            done_count += 1
            finished(done_count, seed, variant, result)
    if failures:
        raise RuntimeError(f"{len(failures)} cell(s) failed:\n" + "\n".join(failures))
