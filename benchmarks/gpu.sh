#!/usr/bin/env bash
# The paper protocol's projection on one GPU (or, with fewer episodes, on a CPU): every seed of
# both algorithms in one process. Prints episodes/s, the projected full-protocol time and the
# peak memory; finishes in under 5 minutes on a GPU.
#
#   benchmarks/gpu.sh                      # paper preset, 10 seeds, VDN and CA-VDN
#   benchmarks/gpu.sh --episodes 40        # fewer episodes (the CPU default is 40)
#   PYTHON=.venv/bin/python benchmarks/gpu.sh --preset tiny --episodes 4 --seeds 2
#
# On a GPU machine: pip install -e . 'jax[cuda12]' first; JAX picks the GPU by itself.
set -euo pipefail
cd "$(dirname "$0")/.."
# PYTHON may carry words (e.g. "nice .venv/bin/python"): left unquoted on purpose.
exec ${PYTHON:-python} benchmarks/bench_gpu.py "$@"
