"""How arrays become rows and back: the one codec of the episode store.

Every stored vector (a step's state, next state and command, a calibration sample's feature)
is one row's raw little-endian float32 bytes; actions are integers, rewards doubles holding
float32 values. `pack_steps` validates and encodes the steps of an episode (whole, or the
next few of an open one), `unpack_steps` decodes bulk-selected step columns. Decoding is
`np.frombuffer` over the joined bytes, so a reload gives back exactly the float32 values
written and no Python object is built per value.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from studies.store.errors import StoreError

F32 = np.dtype("<f4")
"""On-disk dtype of every stored array (little-endian float32)."""

StepRow = tuple[int, bytes, bytes, bytes, int, float]
"""(t, state, next_state, command, action, reward): one row of `steps` without episode_id."""


def f32_array(x: np.ndarray, name: str, shape: tuple[int, ...]) -> np.ndarray:
    """`x` as contiguous little-endian float32 of exactly `shape`; StoreError otherwise."""
    a = np.asarray(x)
    if a.shape != shape:
        raise StoreError(f"{name} has shape {a.shape}, expected {shape}")
    return np.ascontiguousarray(a, dtype=F32)


def int_array(x: np.ndarray, name: str, n: int) -> np.ndarray:
    """`x` as (n,) int64; integral floats are accepted, anything else is a StoreError."""
    a = np.asarray(x)
    if a.shape != (n,):
        raise StoreError(f"{name} has shape {a.shape}, expected ({n},)")
    if a.dtype.kind not in "iub":
        if a.dtype.kind == "f" and np.all(np.isfinite(a)) and np.all(a == np.round(a)):
            a = a.astype(np.int64)
        else:
            raise StoreError(f"{name} must hold integers, got dtype {a.dtype}")
    return a.astype(np.int64)


def pack_vectors(x: np.ndarray, name: str, shape: tuple[int, int]) -> list[bytes]:
    """(n, d) array -> n rows of 4*d bytes each (validated against `shape`)."""
    n, d = shape
    raw = f32_array(x, name, shape).tobytes()
    k = 4 * d
    return [raw[i * k : (i + 1) * k] for i in range(n)]


def unpack_vectors(rows: Sequence[bytes], dim: int) -> np.ndarray:
    """Rows of float32 bytes -> a read-only (n, dim) view over their joined bytes."""
    return np.frombuffer(b"".join(rows), F32).reshape(len(rows), dim)


def pack_steps(
    states: np.ndarray,
    next_states: np.ndarray,
    commands: np.ndarray,
    actions: np.ndarray,
    rewards: np.ndarray,
    *,
    state_dim: int,
    command_dim: int,
    t0: int = 0,
) -> list[StepRow]:
    """Validated step rows t0 .. t0+n-1 (n = len(actions)); each array must have n rows."""
    n = len(np.asarray(actions))
    s = pack_vectors(states, "states", (n, state_dim))
    ns = pack_vectors(next_states, "next_states", (n, state_dim))
    c = pack_vectors(commands, "commands", (n, command_dim))
    a = int_array(actions, "actions", n).tolist()
    r = f32_array(rewards, "rewards", (n,)).astype(np.float64).tolist()
    return [(t0 + i, s[i], ns[i], c[i], a[i], r[i]) for i in range(n)]


@dataclass
class StepArrays:
    """Decoded steps, one row per stored step (the order of the columns given)."""

    states: np.ndarray
    """(n, state_dim) float32."""
    next_states: np.ndarray
    """(n, state_dim) float32."""
    commands: np.ndarray
    """(n, command_dim) float32."""
    actions: np.ndarray
    """(n,) int64."""
    rewards: np.ndarray
    """(n,) float32."""


def unpack_steps(
    state: Sequence[bytes],
    next_state: Sequence[bytes],
    command: Sequence[bytes],
    action: Sequence[int],
    reward: Sequence[float],
    *,
    state_dim: int,
    command_dim: int,
    copy: bool = False,
) -> StepArrays:
    """Step columns as selected (bytes, bytes, bytes, int, float) -> arrays.

    copy=False gives read-only views of the vectors (enough to scatter them into padded
    arrays); copy=True gives arrays an Episode may own and modify."""
    vec = [
        unpack_vectors(col, dim)
        for col, dim in ((state, state_dim), (next_state, state_dim), (command, command_dim))
    ]
    if copy:
        vec = [v.astype(np.float32) for v in vec]
    return StepArrays(
        states=vec[0],
        next_states=vec[1],
        commands=vec[2],
        actions=np.asarray(action, np.int64).reshape(-1),
        rewards=np.asarray(reward, np.float64).astype(np.float32).reshape(-1),
    )
