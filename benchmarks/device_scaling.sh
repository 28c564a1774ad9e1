#!/usr/bin/env bash
# The GHN scaling benchmark (paper Figure 3) on a GPU, as one prepared command for a session
# that is lent a device machine (see the README's "GPU" note). About 5 minutes on an H100.
#
#   device run:  bash benchmarks/device_scaling.sh          (writes under $OUT, which comes back)
#   locally:     DEVICE=cpu AGENTS="192 384" OUT=/tmp/x bash benchmarks/device_scaling.sh
#
# Uses the machine's own python3 and PyTorch (no install: PYTHONPATH points at this tree; checked
# here with DEVICE=cpu in a bare venv of torch 2.13, numpy 2.4, scipy, tqdm, pyyaml, matplotlib,
# safetensors, the packages the device image has). The
# Transformer baseline runs on the same device in the same run, so the ratios compare like with
# like; for a CPU baseline on that machine, run it again with DEVICE=cpu.
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
out="${OUT:-/tmp/ehope_device}"
device="${DEVICE:-cuda}"
agents="${AGENTS:-32 64 128 192 256 384 1024 4096 16384}"
py="${PYTHON:-python3}"
mkdir -p "$out"
{ nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>/dev/null || echo "no nvidia-smi"; \
  "$py" -c 'import torch; print("torch", torch.__version__, "cuda", torch.version.cuda, torch.cuda.is_available())'; } \
  | tee "$out/machine.txt"
# GHN routes 0-2 with the default ("auto", which is Cholesky-QR off the CPU) and the polar
# retraction, Householder on the deep route, the 6-block Transformer; interleaved, 5 repeats.
"$py" -m ehope bench scaling --device "$device" --threads 1 --agents $agents --repeats 5 --max-seconds 30 \
  --polar-route 0 1 2 --qr-route 2 --cholesky-route --out "$out" --name "scaling_$device" --no-progress --force 2>&1 \
  | tee "$out/scaling_$device.log"
