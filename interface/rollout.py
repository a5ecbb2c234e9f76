"""Batched rollouts: a domain, an interface and a user, n episodes at once.

`rollout` returns `interface.dataset.Episode`s (the one dataset abstraction);
`evaluate` returns the paper's two figures, success rate and mean episode
length (timeouts count as max_steps, as in the paper's Table II).
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from interface.dataset import Episode
from interface.domains import make_batch_domain


class Interface(Protocol):
    """Anything that maps commands to actions, batched over n episodes (docs/design.md,
    "Interfaces")."""

    kind: str
    version: str

    def reset(self, n: int) -> None: ...

    def act(self, states: np.ndarray, commands: np.ndarray) -> np.ndarray: ...


def rollout(
    domain_name: str,
    interface: Interface,
    user: Any,
    n_episodes: int,
    rng: np.random.Generator | int,
    goals: np.ndarray | None = None,
    batch: int = 500,
    meta: dict[str, Any] | None = None,
    domain_kw: dict[str, Any] | None = None,
) -> list[Episode]:
    """Run n_episodes (in parallel chunks of `batch`) and return them as Episodes.

    rng: a Generator, or an int seed (then recorded as meta["seed"]).
    goals: (n_episodes,) goal per episode, or None to draw them from rng.
    meta: extra provenance merged into every Episode.meta (e.g. {"seed": 3}).
    """
    seed = None
    if isinstance(rng, (int, np.integer)):
        seed, rng = int(rng), np.random.default_rng(int(rng))
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    if goals is not None:
        goals = np.asarray(goals, dtype=np.int64).reshape(-1)
        if len(goals) != n_episodes:
            raise ValueError(f"goals has {len(goals)} entries, expected {n_episodes}")
    base_meta = {
        "interface_kind": getattr(interface, "kind", type(interface).__name__),
        "interface_version": str(getattr(interface, "version", "")),
        "user": user.describe() if hasattr(user, "describe") else {},
        "seed": seed,
    }
    base_meta.update(meta or {})
    episodes: list[Episode] = []
    for start in range(0, n_episodes, batch):
        n = min(batch, n_episodes - start)
        chunk_goals = None if goals is None else goals[start : start + n]
        episodes += _rollout_chunk(
            domain_name, interface, user, n, rng, chunk_goals, base_meta, start, domain_kw or {}
        )
    return episodes


def _rollout_chunk(
    domain_name: str,
    interface: Interface,
    user: Any,
    n: int,
    rng: np.random.Generator,
    goals: np.ndarray | None,
    base_meta: dict[str, Any],
    first_index: int,
    domain_kw: dict[str, Any],
) -> list[Episode]:
    env = make_batch_domain(domain_name, n, **domain_kw)
    states = env.reset(rng, goals)
    user.reset(env.goals, rng)
    interface.reset(n)
    t_max = env.max_steps
    buf_s = np.zeros((t_max, n, env.state_dim), np.float32)
    buf_s2 = np.zeros_like(buf_s)
    buf_x: np.ndarray | None = None
    buf_a = np.zeros((t_max, n), np.int64)
    buf_r = np.zeros((t_max, n), np.float32)
    lengths = np.zeros(n, np.int64)
    for t in range(t_max):
        active = ~env.done
        if not active.any():
            break
        commands = np.asarray(user.command(states), dtype=np.float32)
        actions = np.asarray(interface.act(states, commands), dtype=np.int64).reshape(n)
        if buf_x is None:
            buf_x = np.zeros((t_max, n, commands.shape[1]), np.float32)
        next_states, success, _ = env.step(actions)
        buf_s[t], buf_s2[t], buf_x[t], buf_a[t] = states, next_states, commands, actions
        buf_r[t] = success.astype(np.float32)
        lengths[active] += 1
        states = next_states
    out = []
    for i in range(n):
        t = int(lengths[i])
        out.append(
            Episode(
                domain=domain_name,
                goal=int(env.goals[i]),
                states=buf_s[:t, i].copy(),
                next_states=buf_s2[:t, i].copy(),
                commands=buf_x[:t, i].copy(),
                actions=buf_a[:t, i].copy(),
                rewards=buf_r[:t, i].copy(),
                success=bool(env.succeeded[i]),
                meta={**base_meta, "episode_index": first_index + i},
            )
        )
    return out


def summarize(episodes: list[Episode]) -> dict[str, Any]:
    """Success rate and mean length (timeouts included) of a list of episodes."""
    success = np.array([e.success for e in episodes], bool)
    lengths = np.array([e.length for e in episodes], np.int64)
    return {
        "success_rate": float(success.mean()),
        "mean_length": float(lengths.mean()),
        "mean_length_successful": float(lengths[success].mean()) if success.any() else None,
        "n_episodes": int(len(episodes)),
    }


def evaluate(
    domain_name: str,
    interface: Interface,
    user: Any,
    n_episodes: int,
    rng: np.random.Generator | int,
    goals: np.ndarray | None = None,
    batch: int = 500,
    domain_kw: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """dict(success_rate, mean_length, n_episodes, mean_length_successful)."""
    return summarize(
        rollout(domain_name, interface, user, n_episodes, rng, goals, batch, domain_kw=domain_kw)
    )
