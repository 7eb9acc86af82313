#!/usr/bin/env bash
# GPU readiness check (never run by CI; nothing else in the project needs a GPU): on a machine
# with an NVIDIA GPU, installs JAX's CUDA plugin into the project venv if JAX does not see a
# GPU yet, then prints one JSON line per benchmark: the update throughput of every algorithm at
# T=10 and of SAC at T=50, the on-device Brax epoch, and the MT10 training loop (acting on the
# host CPU, overlapped with the updates on the GPU).
#
#     bash experiments/gpu_check.sh [SECONDS]      # SECONDS per measurement, default 10
set -euo pipefail
cd "$(dirname "$0")/.."
SECONDS_EACH=${1:-10}
make setup >/dev/null
PY=.venv/bin/python
if [ "$($PY -c 'import jax; print(jax.default_backend())')" != "gpu" ]; then
  echo "JAX sees no GPU: installing the CUDA plugin (.[gpu])" >&2
  $PY -m pip install --quiet -e '.[gpu]'
fi
$PY -c 'import jax; assert jax.default_backend() == "gpu", jax.devices(); print(jax.devices())'
$PY experiments/bench.py update --tasks 10 --batch 128 --algo all --seconds "$SECONDS_EACH"
$PY experiments/bench.py update --tasks 50 --batch 128 --seconds "$SECONDS_EACH"
$PY experiments/bench.py brax --tasks cheetah-vel --seconds "$SECONDS_EACH"
$PY experiments/bench.py train --tasks mt10 --seconds "$SECONDS_EACH"
