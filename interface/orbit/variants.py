"""Every row of the paper's ablation tables as one frozen spec, in one registry.

A `Variant` says what one algorithm is made of (which encoders exist, what the values and the
policy condition on, how the trajectory encoder is trained, which offline data it sees) and
how the tables show it (row name, the paper's question and numbers). Code asks the spec,
never the name: `variant_spec(cfg).acts_on == "command"`, not `cfg.variant == "vanilla_iql"`.
The registry's order is the paper's row order (Table I).

The offline subset of Q9 (`offline_episodes`) has one rule, `offline_subset`: a random subset
drawn with the run's seed (without replacement, kept in episode order), for `orbit ablate`
and `orbit pretrain --variant offline_500` alike. The whole dataset is used when it has no
more episodes than the subset asks for.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

if TYPE_CHECKING:
    from interface.dataset import TrajectoryDataset

ValuesOn = Literal["trajectory", "prefix", "command"]
ActsOn = Literal["history", "trajectory_gru", "command"]


@dataclass(frozen=True)
class Variant:
    """One algorithm (or evaluation-only row) of the ablation tables."""

    name: str
    """Registry key, `--variant` and `OrbitConfig.variant`."""
    row: str
    """Row name in the Markdown tables."""
    question: str | None = None
    """The paper's ablation question (Sec. V: "Q1".."Q10"); None for the main rows."""
    paper: tuple[float, float, float, float] | None = None
    """Table I (navigation): success rate mean, std (%), episode length mean, std."""
    paper_lander: tuple[float, float] | None = None
    """Table II, Lunar Lander column: success rate mean, std (%)."""
    paper_pushing: tuple[float, ...] | None = None
    """Table II, Sawyer pushing column (one person's webcam commands, 100 episodes, 1 seed):
    success rate (%), with its std where the paper gives one."""
    learned: bool = True
    """False for the directional interface (calibrated on the user, not trained)."""
    greedy: bool | None = None
    """Evaluation-only rows: ORBIT's checkpoint of the same seed, acting by argmax (True) or by
    sampling (False) whatever the preset says. None: the row trains its own agent."""
    values_on: ValuesOn | None = "trajectory"
    """What Q and V condition on besides s: "trajectory" (e_phi's embedding of the whole
    trajectory), "prefix" (e_phi of the trajectory so far, per step; Q7), "command" (x_t;
    vanilla IQL), or None (no Q and V: behaviour cloning)."""
    acts_on: ActsOn = "history"
    """What the policy conditions on besides s: "history" (e_eta over the last window),
    "trajectory_gru" (e_phi run step by step, fed zero rewards while acting; Q6) or
    "command" (x_t; vanilla IQL)."""
    end_to_end_encoder: bool = False
    """Q8: e_phi trained jointly with Q and V (its steps come out of the value steps)
    instead of alone in stage 1."""
    successes_only: bool = False
    """Train on the successful offline episodes only (filtered BC)."""
    offline_episodes: int | None = None
    """Q9: train on a seeded random subset of this many offline episodes (`offline_subset`)."""
    offline_stage: bool = True
    """False: no pretraining at all; online RL from scratch (Q10)."""
    shares_orbit_encoder: bool = False
    """Stage 1 is ORBIT's exactly: the ablation reuses ORBIT's e_phi of the same seed."""
    config: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))
    """`OrbitConfig` fields this variant changes (applied after the domain preset and scale)."""

    def __post_init__(self) -> None:
        if (self.values_on == "command") != (self.acts_on == "command") and self.trains:
            raise ValueError(f"{self.name}: values and policy must both condition on x_t or not")
        object.__setattr__(self, "config", MappingProxyType(dict(self.config)))

    @property
    def trains(self) -> bool:
        """Trains an agent of its own (not the directional interface, not an evaluation row)."""
        return self.learned and self.greedy is None

    @property
    def trajectory_encoder(self) -> bool:
        """e_phi and d_psi exist (the values condition on an embedding of the trajectory)."""
        return self.values_on in ("trajectory", "prefix")

    @property
    def history_encoder(self) -> bool:
        """e_eta exists (the policy conditions on an embedding of the recent history)."""
        return self.acts_on == "history"

    @property
    def has_values(self) -> bool:
        """Q and V exist (everything but behaviour cloning)."""
        return self.values_on is not None


def _registry(*variants: Variant) -> dict[str, Variant]:
    return {v.name: v for v in variants}


VARIANTS: Mapping[str, Variant] = MappingProxyType(
    _registry(
        Variant(
            "directional",
            "Directional Interface (Baseline)",
            paper=(79.9, 5.8, 98, 8),
            paper_lander=(66.9, 1.8),
            paper_pushing=(57.9, 4.8),
            learned=False,
        ),
        Variant(
            "bc",
            "Behavior Cloning (Baseline) (Q1)",
            "Q1",
            paper=(72.5, 0.3, 117, 1),
            values_on=None,
        ),
        Variant(
            "filtered_bc",
            "Filtered Behavior Cloning (Baseline) (Q2)",
            "Q2",
            paper=(90.0, 0.2, 95, 1),
            values_on=None,
            successes_only=True,
        ),
        Variant(
            "vanilla_iql",
            "Vanilla IQL (Baseline) (Q3)",
            "Q3",
            paper=(28.5, 0.3, 147, 1),
            values_on="command",
            acts_on="command",
        ),
        Variant(
            "orbit",
            "**ORBIT (Ours)**",
            paper=(95.2, 1.0, 66, 2),
            paper_lander=(85.5, 1.1),
            paper_pushing=(73.0,),
        ),
        Variant("orbit_greedy", "ORBIT, greedy actions (same checkpoint)", greedy=True),
        Variant("orbit_sampled", "ORBIT, sampled actions (same checkpoint)", greedy=False),
        Variant(
            "no_nda",
            "ORBIT w/o NDA (Q4)",
            "Q4",
            paper=(29.7, 1.3, 146, 2),
            config={"use_nda": False},
        ),
        Variant(
            "no_vib",
            "ORBIT w/o VIB (Q5)",
            "Q5",
            paper=(35.9, 3.9, 139, 4),
            config={"beta1": 0.0, "beta3": 0.0},
        ),
        Variant(
            "no_history_encoder",
            "ORBIT w/o Separate History Encoder (Q6)",
            "Q6",
            paper=(68.9, 1.9, 95, 4),
            acts_on="trajectory_gru",
            shares_orbit_encoder=True,
        ),
        Variant(
            "partial_traj_embedding",
            "ORBIT w/ Partial Trajectory Embedding (Q7)",
            "Q7",
            paper=(66.9, 3.8, 106, 4),
            values_on="prefix",
            shares_orbit_encoder=True,
        ),
        Variant(
            "end_to_end_encoder",
            "ORBIT w/ End-to-End Trajectory Encoder (Q8)",
            "Q8",
            paper=(27.9, 0.6, 148, 1),
            end_to_end_encoder=True,
            config={"beta1": 0.05},  # App. B: beta1 = 0.05 for Q8
        ),
        Variant(
            "offline_500",
            "ORBIT w/ 500 Offline Trajectories (Q9)",
            "Q9",
            paper=(89.5, 2.1, 77, 3),
            offline_episodes=500,
        ),
        Variant(
            "offline_100",
            "ORBIT w/ 100 Offline Trajectories (Q9)",
            "Q9",
            paper=(69.3, 11.7, 103, 11),
            offline_episodes=100,
        ),
        Variant(
            "no_pretraining",
            "ORBIT w/o Offline Pre-Training (Q10)",
            "Q10",
            paper=(17.9, 0.3, 176, 1),
            offline_stage=False,
            config={"online_from_scratch": True, "beta4": 0.0},
        ),
    )
)
"""Every row, in the paper's order (Table I)."""

TRAINED_VARIANTS = tuple(name for name, v in VARIANTS.items() if v.trains)
"""The names `make_config` (and `orbit pretrain --variant`) accept."""


def get_variant(name: str) -> Variant:
    """The spec of `name`; ValueError naming the known ones otherwise."""
    try:
        return VARIANTS[name]
    except KeyError:
        raise ValueError(f"unknown variant {name!r}; expected one of {list(VARIANTS)}") from None


def variant_spec(cfg: Any) -> Variant:
    """The spec of an `OrbitConfig` (anything with a `variant` name)."""
    return get_variant(cfg.variant)


def default_ablation(domain: str) -> list[str]:
    """The rows `orbit ablate` runs when none are named: every navigation row but
    "orbit_sampled" (ORBIT's navigation preset samples, so it would repeat "orbit"); for the
    other domains Table II's two rows plus sampling (their presets act greedily)."""
    if domain == "nav":
        return [name for name in VARIANTS if name != "orbit_sampled"]
    return ["directional", "orbit", "orbit_sampled"]


def paper_table(domain: str) -> dict[str, tuple[float, ...]]:
    """The paper's numbers per row: Table I for navigation, Table II's column otherwise."""
    if domain == "nav":
        return {name: v.paper for name, v in VARIANTS.items() if v.paper is not None}
    if domain == "lander":
        return {name: v.paper_lander for name, v in VARIANTS.items() if v.paper_lander}
    if domain == "pushing":
        return {name: v.paper_pushing for name, v in VARIANTS.items() if v.paper_pushing}
    return {}


def offline_subset(data: TrajectoryDataset, variant: Variant, seed: int) -> TrajectoryDataset:
    """The offline data `variant` trains on: for Q9 a random subset of
    `variant.offline_episodes` episodes drawn with `seed` (kept in episode order), else all."""
    n = variant.offline_episodes
    if n is None or n >= data.n_episodes:
        return data
    idx = np.random.default_rng(seed).choice(data.n_episodes, n, replace=False)
    return data.subset(np.sort(idx))
