#!/usr/bin/env bash
# Creates .venv and installs avr with its test extras. torch is pinned to the CPU build
# (pyproject.toml), installed first so that pytorch-kinematics does not pull a CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q torch==2.13.0
.venv/bin/python -m pip install -q -e ".[test]"
