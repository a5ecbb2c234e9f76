"""The wall push's fast path (skip points clear of every wall) gives the loop's positions
exactly, for points inside, near and far from the capsules, alone and in batches."""

from __future__ import annotations

import numpy as np
import pytest

from interface.domains.navigation import (
    ARENA_HALF,
    WALL_RADIUS,
    _push_out_of_walls,
    _push_out_of_walls_loop,
    distance_to_walls,
)


@pytest.mark.parametrize("n", [1, 7, 500])
def test_fast_path_equals_the_loop_bit_for_bit(n):
    rng = np.random.default_rng(n)
    for _ in range(40):
        p = rng.uniform(-ARENA_HALF, ARENA_HALF, size=(n, 2))
        p[: n // 2] *= rng.uniform(0, 0.08, size=(n // 2, 1)) / ARENA_HALF  # many near walls
        prev = p - rng.normal(0, 0.01, size=p.shape)
        got = _push_out_of_walls(p.copy(), prev)
        want = _push_out_of_walls_loop(p.copy(), prev)
        assert np.array_equal(got, want)


def test_points_inside_a_capsule_are_pushed_to_its_surface():
    p = np.array([[0.01, 0.5], [0.3, 0.3]])  # inside the top x = 0 wall; clear of walls
    out = _push_out_of_walls(p.copy(), p - np.array([[0.01, 0.0], [0.0, 0.0]]))
    assert distance_to_walls(out[:1])[0] == pytest.approx(WALL_RADIUS)
    assert np.array_equal(out[1], p[1])
