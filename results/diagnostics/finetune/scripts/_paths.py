"""Where these scripts find the repository (they were first run with an absolute path written in).

The checkpoints they fine-tune are made by the commands that wrote their results:
`orbit recorded --scale cpu --out results/recorded_cpu` (results/recorded_cpu/pretrained.pt) and
`orbit ablate --domain nav --scale cpu --out results/ablation_cpu`
(results/ablation_cpu/ckpt/orbit_seed0.pt).
"""

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[4]
sys.path.insert(0, str(REPO))
