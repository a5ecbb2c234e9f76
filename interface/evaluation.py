"""`orbit evaluate`'s recipe: one interface kind, several seeds, a fresh user, calibration and
episodes per seed (seeds from interface/streams.py); mean and std over the seeds."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from interface.users.base import User
from interface.users.factory import calibration_samples, make_user


def build_interface(
    kind: str, domain: str, user: Any, rng: Any, samples_per_direction: int, **options: Any
) -> Any:
    """An interface of `kind` for `domain` (calibrated on `user` where the kind needs it)."""
    if kind == "directional":
        from interface.directional import DirectionalInterface

        return DirectionalInterface.calibrate(domain, user, rng, samples_per_direction)
    if kind == "orbit":  # a trained checkpoint (options["ckpt"]), any variant
        from interface.orbit import OrbitAgent

        agent = OrbitAgent.load(options["ckpt"])
        if agent.cfg.domain != domain:
            raise ValueError(f"checkpoint is for domain {agent.cfg.domain!r}, not {domain!r}")
        return agent.as_interface()
    raise ValueError(f"unknown --interface {kind!r} (known: directional, orbit)")


def run_evaluation(
    domain: str,
    interface_kind: str,
    episodes: int,
    seeds: list[int],
    user: str = "simulated",
    participant: int | None = None,
    samples_per_direction: int | None = None,
    gaze_session: str = "default",
    gaze_root: Path | None = None,
    batch: int = 500,
    domain_kw: dict[str, Any] | None = None,
    stream: str = "test",
    users: Callable[[int], User] | None = None,
    **interface_options: Any,
) -> dict[str, Any]:
    """Evaluate one interface kind over several seeds; per seed a fresh user (simulated:
    projection seed = participant, else the seed), a fresh calibration and fresh episodes.
    Returns mean and std over seeds.

    user: a kind for `make_user`; or, with `users` (experiment seed -> user, e.g. a stored
    study participant), only the name the result gives it. samples_per_direction: None = 10
    for simulated users, 20 for real gaze (`calibration_samples`). stream: which seeds draw
    the calibration and the episodes (interface/streams.py)."""
    from interface.domains import DOMAINS
    from interface.rollout import evaluate
    from interface.streams import directional_evaluation_seeds

    if domain not in DOMAINS:
        raise ValueError(f"unknown domain {domain!r}; known: {sorted(DOMAINS)}")
    if episodes < 1 or not seeds:
        raise ValueError("--episodes must be >= 1 and at least one --seed is needed")

    def user_of(seed: int) -> User:
        if users is not None:
            return users(seed)
        return make_user(domain, user, participant, seed=seed, session=gaze_session, root=gaze_root)

    t0 = time.perf_counter()
    per_seed = []
    samples = samples_per_direction
    for seed in seeds:
        calib_ss, rollout_ss = directional_evaluation_seeds(seed, stream)
        u = user_of(seed)
        samples = calibration_samples(u) if samples_per_direction is None else samples
        iface = build_interface(
            interface_kind,
            domain,
            u,
            np.random.default_rng(calib_ss),
            samples,
            **interface_options,
        )
        res = evaluate(
            domain,
            iface,
            u,
            episodes,
            np.random.default_rng(rollout_ss),
            batch=batch,
            domain_kw=domain_kw,
        )
        per_seed.append({"seed": seed, "user": u.describe(), **res})
    sr = np.array([r["success_rate"] for r in per_seed])
    ml = np.array([r["mean_length"] for r in per_seed])
    return {
        "interface": interface_kind,
        "domain": domain,
        "user": user,
        "participant": participant,
        "episodes_per_seed": episodes,
        "seeds": list(seeds),
        "samples_per_direction": samples,
        "stream": stream,
        "domain_kw": domain_kw or {},
        "success_rate": float(sr.mean()),
        "success_rate_std": float(sr.std()),
        "mean_length": float(ml.mean()),
        "mean_length_std": float(ml.std()),
        "per_seed": per_seed,
        "wall_time_s": round(time.perf_counter() - t0, 3),
    }
