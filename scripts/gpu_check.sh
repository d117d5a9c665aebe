#!/usr/bin/env bash
# GPU check: a batched ManiSkill GPU env, a collection, 200 steps of each training stage on CUDA, a 10-episode
# evaluation and the latency benchmark's GPU column; writes OUT/gpu_check.json (default runs/gpu_check).
# Exit 0: every step passed; 1: a step failed (see the JSON); 2: no CUDA device.
# NATIVEMEM_GPU_CHECK_DRY=1: only check every step's command line (no device needed).
set -u
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-.venv/bin/python}"
[ -x "$PYTHON" ] || PYTHON=python
exec timeout 480 "$PYTHON" scripts/gpu_check.py --out "${1:-runs/gpu_check}"
