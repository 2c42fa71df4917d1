#!/usr/bin/env bash
# One device run of the training recipe (fits one 10-minute command): resumes the run in
# $RUN from its checkpoints (or the committed models/checkpoints/real-*.pt), trains the base
# stage and then the DiffuVolume stage on the GPU, and copies checkpoints and logs to $OUT.
#   RUN=models/runs/real BASE_MIN=5 DV_MIN=2 bash models/gpu_train.sh
# The same stages run on CPU with the commands in models/README.md; nothing here is GPU-only
# but `--device cuda` and the renderer processes (the GPU outruns one renderer).
set -euo pipefail
cd "$(dirname "$0")/.."
RUN=${RUN:-models/runs/real}
WORKERS=${WORKERS:-$(( $(nproc) - 2 ))}
mkdir -p "$RUN"
for s in match base dv; do
  if [ ! -f "$RUN/$s.pt" ] && [ -f "models/checkpoints/real-$s.pt" ]; then
    cp "models/checkpoints/real-$s.pt" "$RUN/$s.pt"
    cp "models/checkpoints/real-$s.log" "$RUN/$s.log" 2>/dev/null || true
  fi
done
python3 -c "import torch; assert torch.cuda.is_available(), 'no CUDA device'; print(torch.cuda.get_device_name(0))"
python3 -m models.train --stage base --device cuda --workers "$WORKERS" --threads 4 \
  --minutes "${BASE_MIN:-5}" --batch 16 --out "$RUN"
python3 -m models.train --stage dv --device cuda --workers "$WORKERS" --threads 4 \
  --minutes "${DV_MIN:-2}" --batch 16 --lr 5e-4 --base-filter 1 --out "$RUN"
if [ -n "${OUT:-}" ]; then cp "$RUN"/*.pt "$RUN"/*.log "$OUT"/; fi
