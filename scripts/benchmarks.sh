#!/usr/bin/env bash
# Regenerates BENCHMARKS.md (and docs/bench/: the JSON of the run and one latency
# histogram SVG per row) from one release run of `failpatch bench`: every scenario, then
# the 50 Hz controller for 10,000 ticks, then the patch and the controller again with one
# busy process, without and with real-time placement (--rt needs root). Run it on a quiet
# machine; it takes ~20 minutes.
# ITERS and TICKS override the defaults (e.g. ITERS=200 TICKS=500 for a quick look).
set -euo pipefail
cd "$(dirname "$0")/.."
iters=${ITERS:-1000}
ticks=${TICKS:-10000}
out=docs/bench
# The ONNX Runtime peer needs the onnxruntime wheel's library (scripts/test.sh makes the venv).
if [[ ! -x .venv/bin/python ]]; then
  python3 -m venv .venv
  .venv/bin/pip install --quiet -r tests/reference/requirements.txt
fi
cargo build --release --locked -p failpatch-cli --bin failpatch
rm -rf "$out" && mkdir -p "$out/plots"
bin="${CARGO_TARGET_DIR:-target}/release/failpatch"
run_all="failpatch bench --scenario all --iters $iters --json $out/all.json --plots $out/plots/all"
run_ctl="failpatch bench --scenario controller --ticks $ticks --json $out/controller.json --plots $out/plots/controller"
run_load="failpatch bench --scenario patch-null,patch-expert,patch-expert-bf16,controller --iters $iters --ticks $ticks --load 1 --json $out/load.json --plots $out/plots/load"
run_rt="failpatch bench --scenario patch-null,patch-expert,patch-expert-bf16,controller --iters $iters --ticks $ticks --load 1 --rt --json $out/load-rt.json --plots $out/plots/load-rt"
$bin ${run_all#failpatch }
$bin ${run_ctl#failpatch }
$bin ${run_load#failpatch }
$bin ${run_rt#failpatch }
# The optional PyTorch bf16 peer: TORCH_PYTHON=/path/to/python-with-torch.
rm -f "$out/torch.json"
if [[ -n "${TORCH_PYTHON:-}" ]]; then
  "$TORCH_PYTHON" benches/torch_peer/torch_bf16_peer.py --failpatch "$bin" --iters "$iters" --json "$out/torch.json"
fi
.venv/bin/python scripts/render_benchmarks.py \
  "$(printf '%s\n%s\n%s\n%s\n%s' 'bash scripts/benchmarks.sh   # runs, in release:' "$run_all" "$run_ctl" "$run_load" "$run_rt")" \
  BENCHMARKS.md "$out/all.json" "$out/controller.json" "$out/load.json" "$out/load-rt.json"
echo "wrote BENCHMARKS.md"
