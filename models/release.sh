#!/usr/bin/env bash
# Turns a trained checkpoint into what ships: the ONNX bundle (checked in onnxruntime), its
# int8 aggregators, the drone's NNEF conversion, the Rust parity fixtures and the demo
# pictures. The default sampler options are the ones chosen on validation data.
#   PY=.venv/bin/python models/release.sh models/runs/real/dv.pt --preset acvnet-sceneflow --steps 3 --no-renewal --no-integration
set -euo pipefail
cd "$(dirname "$0")/.."
CKPT=$1; shift
PY=${PY:-python3}
$PY -m models.export --ckpt "$CKPT" --out models/bundle "$@"
$PY -m models.quantize --bundle models/bundle --ckpt "$CKPT"
$PY -m models.fixtures --ckpt "$CKPT" --out tests/fixtures
# dv reads the folder it is given; rebuilt afterwards, it embeds the new bundles.
cargo build -q --profile ci -p dv-cli
DV=${CARGO_TARGET_DIR:-target}/ci/dv
rm -rf models/bundle-nnef
"$DV" model convert models/bundle models/bundle-nnef
cargo build -q --profile ci -p dv-cli
OUT=$(mktemp -d)
"$DV" demo --out "$OUT"
cp "$OUT/disparity_color.png" dv-cli/assets/demo_disparity_color.png
cp "$OUT/ground_truth_color.png" dv-cli/assets/demo_ground_truth_color.png
cp "$OUT/real_disparity_color.png" dv-cli/assets/demo_real_disparity_color.png
rm -rf "$OUT"
