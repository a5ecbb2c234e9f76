"""Domain registry: `make_domain(name)` for one episode, `make_batch_domain(name, n)` for many.

Registry names: "nav" (four-rooms navigation), "pushing" (planar kinematic
pusher), "lander" (gymnasium LunarLander, flattened terrain, 5 landing zones).
Modules are imported lazily so that importing the registry does not pull in
Box2D.
"""

from __future__ import annotations

import importlib
from typing import Any

from interface.domains.base import BatchDomain, Domain, SingleFromBatch, StepResult

DOMAINS: dict[str, tuple[str, str, str]] = {
    "nav": ("interface.domains.navigation", "Navigation", "BatchNavigation"),
    "pushing": ("interface.domains.pushing", "Pushing", "BatchPushing"),
    "lander": ("interface.domains.lander", "Lander", "BatchLander"),
}
"""name -> (module, single-episode class, batch class)."""


def _lookup(name: str, which: int) -> Any:
    if name not in DOMAINS:
        raise ValueError(f"unknown domain {name!r}; known: {sorted(DOMAINS)}")
    module = importlib.import_module(DOMAINS[name][0])
    return getattr(module, DOMAINS[name][which])


def make_domain(name: str, **kw: Any) -> Domain:
    """A single-episode domain (the live server's environment)."""
    return _lookup(name, 1)(**kw)


def make_batch_domain(name: str, n: int, **kw: Any) -> BatchDomain:
    """n episodes stepped together (numpy; the lander loops over n Box2D envs)."""
    return _lookup(name, 2)(n, **kw)


def batch_domain_class(name: str) -> type[BatchDomain]:
    """The batch class of a domain (for its constants: state_dim, n_actions, ...)."""
    return _lookup(name, 2)


__all__ = [
    "DOMAINS",
    "BatchDomain",
    "Domain",
    "SingleFromBatch",
    "StepResult",
    "batch_domain_class",
    "make_batch_domain",
    "make_domain",
]
