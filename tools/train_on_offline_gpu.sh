#!/usr/bin/env bash
# Train SALSA in one time-boxed run on a CUDA machine that has Python with PyTorch but no network:
# check the model on CUDA against the CPU, time a training step, train, fit the whitening, export.
#
# Usage (from the repository root): tools/train_on_offline_gpu.sh CONFIG SECONDS OUT
#   CONFIG   training YAML (TrainConfig), e.g. config/train_salsa_gpu.yaml
#   SECONDS  budget of the whole script (s); training stops with a resumable checkpoint early enough
#            to leave FIT_RESERVE_S (default 150 s) for the whitening and the export
#   OUT      folder for what to keep: salsa.pt (the exported weights, float16 with a float32
#            whitening, as salsa_core/weights/salsa.pt), train_log.csv, train_curves.png,
#            train_config.yaml and this script's log, train_on_offline_gpu.log
# Environment: DEVICE (default cuda), PYTHON (default python3), RUN (the run folder, default
# /tmp/salsa_gpu_run: the same command again continues that run), FIT_RESERVE_S, WHEELS (default .whl).
# Packages the machine lacks (pydantic, typer, kiss-icp, rosbags and what they need) travel as wheels
# in WHEELS, made by `make offline-wheels OFFLINE_PYTHON=X.Y` on a machine with the package registries;
# they are installed into /tmp/salsa_site. torch, numpy, scipy, pyyaml, tqdm, rich, shellingham,
# typing-extensions, matplotlib and pytest must be there already (a CUDA image with PyTorch has them).
set -euo pipefail

if [ $# -ne 3 ]; then
  echo "usage: $0 CONFIG SECONDS OUT" >&2
  exit 2
fi
config=$1 budget_s=$2 out=$3
device=${DEVICE:-cuda} python=${PYTHON:-python3} run=${RUN:-/tmp/salsa_gpu_run} reserve_s=${FIT_RESERVE_S:-150} wheels=${WHEELS:-.whl}
started=$SECONDS
mkdir -p "$out"
exec > >(tee -a "$out/train_on_offline_gpu.log") 2>&1
no_time_left() {
  echo "no time left to train: the budget $budget_s s leaves nothing after ${1}FIT_RESERVE_S $reserve_s s" >&2
  exit 2
}
[ "$budget_s" -gt "$reserve_s" ] || no_time_left ""

export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH} PYTHONUNBUFFERED=1
if compgen -G "$wheels/*.whl" > /dev/null; then
  "$python" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/salsa_site "$wheels"/*.whl
  export PYTHONPATH=/tmp/salsa_site:$PYTHONPATH
fi
salsa() { "$python" -m salsa_core.cli.main "$@"; }

echo "== $(date -u +%FT%TZ) device $device, budget $budget_s s"
"$python" -c "import torch; print('torch', torch.__version__, 'CUDA', torch.cuda.is_available() and torch.cuda.get_device_name())"
if [ "$device" = cuda ]; then
  "$python" -m pytest -q -p no:cacheprovider test/test_descriptor_model.py -k "cuda_give_the_same"
fi
"$python" bench/bench_train.py --device "$device" --threads 1 --repeats 3 --max-voxels 2500 0

train_s=$((budget_s - reserve_s - (SECONDS - started)))
[ "$train_s" -gt 0 ] || no_time_left "the checks and "
echo "== training for at most $train_s s into $run"
status=0
salsa train --config "$config" --out "$run" --resume --device "$device" --time-limit "$train_s" || status=$?
if [ "$status" -ne 0 ] && [ "$status" -ne 75 ]; then
  exit "$status"
fi
trained=$("$python" - "$run/checkpoints" <<'PYTHON'
import sys
from pathlib import Path

from salsa_core.train.checkpoint import periodic_checkpoints
from salsa_core.train.trainer import FINAL_CHECKPOINT

final = Path(sys.argv[1]) / FINAL_CHECKPOINT
print(final if final.is_file() else periodic_checkpoints(sys.argv[1])[-1])
PYTHON
)
echo "== whitening on $trained (training exit $status: 75 = stopped by the time limit, resumable)"
salsa fit-pca "$trained" --out "$run/salsa_pca.pt" --device "$device"
salsa export-weights "$run/salsa_pca.pt" --out "$out/salsa.pt"
for file in train_log.csv train_curves.png train_config.yaml; do
  if [ -f "$run/$file" ]; then cp "$run/$file" "$out/"; fi
done
echo "== done in $((SECONDS - started)) s: $out"
