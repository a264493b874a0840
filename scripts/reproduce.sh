#!/usr/bin/env bash
# make reproduce: the paper's protocol. 60 episodes (50 train + 10 val) x 3 grips at 10k
# particles, the paper-size world model (depth 6, width 384, batch 8, 10 epochs; AdamW 5e-4 cosine)
# for SEEDS training seeds, 5 out-of-distribution goals (4-6 grips), CEM 16 x 20, against the
# no-op / random / replay baselines. DINOv2 runs too when DINOV2_WEIGHTS points to the
# official dinov2_vits14_pretrain.pth (nothing is downloaded). Then both goal suites (issue 11) with
# eval.quality's paired table; ORACLE=1 adds the physics oracle. ~2 h on 2 CPU cores.
set -euo pipefail
cd "$(dirname "$0")/.."
export HF_HUB_OFFLINE=1 SVT_LOG=1
OUT=${REPRO_OUT:-outputs/reproduce}
SEEDS=${SEEDS:-"0 1 2"}
BIN=.venv/bin
DATA="$OUT/plasticine_grips"
mkdir -p "$OUT"

if [ -f "$DATA/meta/info.json" ]; then
  echo "== reusing the dataset at $DATA"
else
  echo "== deform-export: the paper's 60 episodes"
  $BIN/deform-export --root="$DATA" --repo_id=local/plasticine_grips
fi

encoders="learned"
if [ -n "${DINOV2_WEIGHTS:-}" ]; then
  [ -f "$DINOV2_WEIGHTS" ] || { echo "error: DINOV2_WEIGHTS=$DINOV2_WEIGHTS is not a file" >&2; exit 1; }
  encoders="learned dinov2"
else
  echo "note: DINOV2_WEIGHTS is not set: the DINOv2 variant is skipped (set it to the official"
  echo "      dinov2_vits14_pretrain.pth; deform-wm never downloads weights)."
fi

paths=()
for enc in $encoders; do
  for seed in $SEEDS; do
    run="$OUT/train/${enc}_seed${seed}"
    paths+=("$run")
    if [ -e "$run/checkpoints/last/pretrained_model/model.safetensors" ]; then
      echo "== reusing $run"; continue
    fi
    rm -rf "$run"
    extra=()
    [ "$enc" = dinov2 ] && extra=(--policy.encoder_weights="$DINOV2_WEIGHTS")
    echo "== deform-train: encoder=$enc seed=$seed, 10 epochs"
    $BIN/deform-train --dataset.repo_id=local/plasticine_grips --dataset.root="$DATA" \
      --output_dir="$run" --epochs=10 --seed="$seed" --policy.encoder="$enc" "${extra[@]}"
  done
done

echo "== deform-eval: the paper's 5 goals, CEM 16 x 20, all checkpoints and the baselines"
rm -rf "$OUT/eval" "$OUT/eval_suites"
$BIN/deform-eval $(printf -- '--policy.path=%s ' "${paths[@]}") --output_dir="$OUT/eval" \
  --plan.samples=16 --plan.iterations=20
$BIN/python -m eval.seeds "$OUT/eval/results.json" | tee "$OUT/eval/seeds.md"

echo "== deform-eval: both goal suites (15 in-horizon + 15 ood goals), paired against no-op"
oracle=()
[ "${ORACLE:-0}" = 1 ] && oracle=(--oracle.enabled=true)  # CEM on the true simulator: hours on a CPU
$BIN/deform-eval $(printf -- '--policy.path=%s ' "${paths[@]}") --output_dir="$OUT/eval_suites" \
  --goals.suite=both --plan.samples=16 --plan.iterations=20 "${oracle[@]}"
echo "results: $OUT/eval/results.md, $OUT/eval/seeds.md, $OUT/eval_suites/quality.md, $OUT/eval*/**/rollouts.rrd"
