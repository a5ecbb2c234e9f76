"""ORBIT (Gao et al.): offline-RL-bootstrapped interfaces, its baselines and ablations.

variants.py     one spec per variant (the registry)  config.py    OrbitConfig + per-domain presets
networks.py     e_phi, d_psi, e_eta, Q, V, pi        losses.py    every loss as a small function
data.py         batches from a TrajectoryDataset
pretrain.py     Alg. 1 lines 1-3 (offline)           finetune.py  Alg. 1 lines 4-17 (FineTuner)
agent.py        OrbitAgent, checkpoints, Interface
experiments.py  Table I/II, fine-tuning curves
"""

from interface.orbit.agent import CheckpointError, OrbitAgent, OrbitInterface
from interface.orbit.config import OrbitConfig, make_config
from interface.orbit.finetune import FineTuner
from interface.orbit.pretrain import pretrain
from interface.orbit.variants import VARIANTS, Variant, get_variant, variant_spec

__all__ = [
    "VARIANTS",
    "CheckpointError",
    "FineTuner",
    "OrbitAgent",
    "OrbitConfig",
    "OrbitInterface",
    "Variant",
    "get_variant",
    "make_config",
    "pretrain",
    "variant_spec",
]
