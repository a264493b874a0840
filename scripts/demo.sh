#!/usr/bin/env bash
# make demo: the whole pipeline on small defaults (~10 min on 2 CPU cores).
# export a small dataset -> train the learned-embedding world model briefly -> plan toward
# held-out goals, execute in the simulator, compare with the baselines -> report + .rrd.
set -euo pipefail
cd "$(dirname "$0")/.."
export HF_HUB_OFFLINE=1 SVT_LOG=1 OMP_NUM_THREADS=${OMP_NUM_THREADS:-2}
OUT=${DEMO_OUT:-outputs/demo}
BIN=.venv/bin
SIM="--sim.n_particles=3000 --sim.grid_size=48"
start=$(date +%s)
mkdir -p "$OUT"

echo "== 1/3 deform-export: 20 episodes (16 train + 4 val) x 3 grips, 3k particles"
$BIN/deform-export --root="$OUT/dataset" --repo_id=local/demo_grips --episodes=20 --val_episodes=4 \
  --overwrite=true $SIM

echo "== 2/3 deform-train: a small learned-embedding world model"
rm -rf "$OUT/train"
$BIN/deform-train --dataset.repo_id=local/demo_grips --dataset.root="$OUT/dataset" \
  --output_dir="$OUT/train" --epochs=30 --batch_size=8 --log_freq=20 \
  --policy.depth=3 --policy.width=192 --policy.n_heads=3 --policy.mlp_dim=768 \
  --policy.encoder_input_size=112 --policy.cem_iterations=10 --seed=0

echo "== 3/3 deform-eval: 3 held-out goals (4-6 grips), CEM 16 x 10, against noop / random / replay"
rm -rf "$OUT/eval"
$BIN/deform-eval --policy.path="$OUT/train" --output_dir="$OUT/eval" --goals.num=3 --random.draws=2

cat <<MSG

demo finished in $(( $(date +%s) - start )) s. Look at:
  $OUT/eval/results.md          goal-reaching table (paper's Table 1 layout + baselines)
  $OUT/eval/results.png         goal vs achieved per goal and method, Chamfer bar chart
  $OUT/train/loss_curves.png    train / validation MSE per epoch
  $OUT/eval/rollouts.rrd        every rollout:  $BIN/rerun --bind 127.0.0.1 $OUT/eval/rollouts.rrd
  $OUT/dataset                  the LeRobot dataset (card: $OUT/dataset/README.md)
  $OUT/train/checkpoints/last/pretrained_model   the checkpoint (model card: README.md)
MSG
