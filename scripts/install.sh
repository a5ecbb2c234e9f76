#!/usr/bin/env bash
# Set up a fresh machine: a virtual environment in .venv with the project and
# its test dependencies, plus the Debian packages the tests use.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
# The CPU wheel first: a bare `torch` requirement could pull a multi-GB CUDA build.
.venv/bin/pip install -q torch==2.13.0
# cluster: Ray, so that CI runs tests/test_ablation_ray.py (about 40 s and 250 MB more)
.venv/bin/pip install -q -e ".[dev,postgres,stats,cluster]"
bash scripts/system-deps.sh
