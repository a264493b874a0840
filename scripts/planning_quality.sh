#!/usr/bin/env bash
# Issue 11's lever study at the demo scale (3k particles, 48^3 grid, the demo-size model, 10 epochs),
# 3 training seeds per configuration, both goal suites (15 goals each), paired against no-op:
#   base   60 exported episodes (50 train = 150 grips = 7.7 min of interaction)
#   ms     the same data, --policy.multistep_weight=1
#   dagger base's data + 25 on-policy episodes planned by base_s<seed> (225 grips = 11.5 min)
#   ctl    base's data + 25 more random episodes (the same 11.5 min: is it the data or its source?)
#   last   base with --policy.temporal_anchor=last (the default before the planner's key/value cache)
#   px196  base at the policy's default input size, 196 px = 14 x 14 patches (the demo size: 112 px, 8 x 8)
#   d210   base's data + 150 more random episodes (600 grips = 30.8 min: 4x the paper's interaction)
#   e30, px196e30  base and px196 trained 30 epochs instead of 10 (750 steps), evaluated with the prior
#   g6px196 px196 on 25 train episodes of 6 grips instead of 50 of 3 (the same 150 grips = 7.7 min)
#   d210px196 px196 on d210's data (30.8 min), evaluated with the prior
#   d500px196 px196 on d210's data + 290 more random episodes (490 train episodes = 1470 grips = 75.4 min: the issue's 10x
#             budget), 6 epochs (1470 steps; d210px196: 1000), evaluated with the prior
#   d500px196e10 d500px196 trained 10 epochs (2450 steps) instead of 6
#   d4px196 px196 on data60 + deform-augment's 7 moved copies of its 50 train episodes (the scene's square
#           symmetries: 400 train episodes, still 150 simulated grips = 7.7 min), 750 steps (px196e30's);
#           d4px196st1500, d4px196st3000 the same, 1500 and 3000 steps, evaluated with the 50 unmoved windows as
#           proposals; d4px196 also with MPC (--mpc=true), the 50 unmoved proposals
#   d4ms    d4px196 with --policy.multistep_weight=1 (the 3-grip open-loop loss), 750 steps, the 50 unmoved proposals
#   d4w384  d4px196 with the dynamics twice as wide (width 384, 6 heads, MLP 1536: the paper's width, depth 3),
#           750 steps; d4w384st1500 the same, 1500 steps; both with the 50 unmoved proposals
#   d500d4px196st1500 px196 on d500's 490 train episodes + their 7 moved copies each (3,920 train episodes, still
#           1470 simulated grips = 75.4 min), 1500 steps; 4 elites kept with the 50 unmoved proposals, and classic
#           CEM and 4 kept with its own 490 (session 32); d500d4px196st2450 the same trained 2450 steps (1.25
#           epochs, as d500px196e10's 2450 without copies), 4 kept with the 50 unmoved proposals and classic CEM
#           with its own 490 (session 33)
#   d4px196lr1e3 d4px196 trained at peak lr 1e-3 instead of 5e-4 (MODEL pins 5e-4 for every other row), 750 steps;
#           open loop on the study's goals and the fresh ones (session 49)
#   d4w384lr1e3 d4w384 trained at peak lr 1e-3, 750 steps; open loop against d4w384 with the same planner (4 kept,
#           20 steps) on the study's goals and the fresh ones (session 50 ran training seed 0 only)
#   d4op, d4ctl d4px196's recipe (750 steps) on data60 + 25 episodes planned by d4px196_s0 with today's planner
#           (deform-collect with the rows' planner flags) and on data60 + 25 more random episodes (data85), each + its
#           copies: the same 11.5 min; open loop on the study's and the fresh goals (session 51; seed 2 in session 52)
#   data_op2, data_ctlp d4op_s0 and d4ctl_s0 each plan the same 25 new collection goals as evaluated, appended to
#           their own data (data_op2 is DAgger's second round, 15.4 min); every d4op / d4ctl seed's prediction error
#           on both sets of new plans (session 52; not trained on)
#   d4op2, d4c110 DAgger's second round: d4px196's recipe on data_op2 (data_op + d4op_s0's 25 plans) and on data110
#           (data85 + 25 more random episodes, seeds 85-109), each + its copies: the same 15.4 min; open loop on the
#           study's and the fresh goals (session 53 ran training seeds 0-1)
#   g6d4px196 d4px196 on data6g's 25 train episodes of 6 grips + their 7 moved copies each (still 150 simulated grips =
#           7.7 min), 750 steps; open loop and MPC from the history at 6 grips with data6g's 100 windows (session 47)
#   and, with base's and px196's checkpoints, CEM 64 x 30 (--plan.label=c64x30) and the elite mean
#   executed instead of the best sample (--plan.pick=mean, label mean); px196 with MPC and at 16 x 5;
#   the data prior (--plan.prior=true) and the cost through the patch decoder (--plan.cost_space=decoded);
#   the 3 seeds planning together (--plan.joint=true); g6px196 planning 6 grips on the ood goals;
#   retrieval (--plan.iterations=0: the training window the model ranks best, no CEM) for d210px196, d500px196.
# The models train with the prior off (--policy.cem_prior=false, the default before 2026-12-15) and with
# classic CEM (--policy.cem_keep_elites=0, the default before 2026-12-20) so that every row plans as measured; the prior rows turn the
# prior on at evaluation, the keep4 row elite reuse (--plan.keep_elites=4: the 4 elites of an iteration
# compete again in the next, session 21), its keep4i10/40/80 rows at other search budgets and keep2 with 2
# elites kept (session 22); d4px196st1500keep4 elite reuse on the 1,500-step models (session 29); and without
# gradient steps on CEM's plan (--policy.cem_grad_steps=0, the default before 2026-12-22; the gd rows, session 34);
# the steps from 4 starts (gd20s4) and the gd0 / gd20 pairs on 15 + 15 fresh goals (fresh_*, session 35); the
# robust steps (gd20n03, gd20n10: --plan.grad_noise=0.03 / 0.1, 4 draws; sessions 36 and 40); MPC on top of the
# steps (gd20mpc: --mpc=true, replan after every grip over the remaining ones; session 42); MPC whose replans
# also see the frames and grips so far (gd20mpch: --mpc_history=true) and start from the previous plan's
# remaining grips too (gd20mpchw: --mpc_warm_start=true; session 43); classic CEM against elite reuse with the steps at
# planner seeds 0 and 1 (keep0gd20ps0 / ps1, keep4gd20ps1b) and MPC from the history with all goals in one CEM call
# per grip (gd20mpchb; session 44, measured in session 45, and at planner seed 1: gd20mpchbps1); MPC from the history
# executing 6 grips toward the ood goals, each replan 3 ahead at most (gd20mpchbg6: --mpc_grips=6; session 46), and
# both again on g6d4px196 (session 47: training seeds 0 and 1 were run); open loop and MPC at 6 grips scored by every
# predicted frame instead of the last (sum: --plan.cost=sum; session 48).
# ~4 h of one core per configuration on this 2-core CPU. Results: $OUT/quality.md
set -euo pipefail
cd "$(dirname "$0")/.."
export HF_HUB_OFFLINE=1 SVT_LOG=1 OMP_NUM_THREADS=1
OUT=${QUALITY_OUT:-outputs/planning_quality}
BIN=.venv/bin
SIM="--sim.n_particles=3000 --sim.grid_size=48"
MODEL="--policy.depth=3 --policy.width=192 --policy.n_heads=3 --policy.mlp_dim=768 --policy.encoder_input_size=112 --policy.cem_prior=false --policy.cem_keep_elites=0 --policy.cem_grad_steps=0 --policy.optimizer_lr=5e-4"
P50="--plan.prior=true --plan.prior_dataset=$OUT/data60"  # propose the 50 unmoved windows (d4 rows)
WIDE="--policy.width=384 --policy.n_heads=6 --policy.mlp_dim=1536"  # d4w384: the paper's width at depth 3
mkdir -p "$OUT"
[ -f "$OUT/data60/meta/info.json" ] || $BIN/deform-export --root="$OUT/data60" --repo_id=local/data60 --episodes=60 \
  --val_episodes=10 --workers=2 $SIM
[ -f "$OUT/extra25/meta/info.json" ] || $BIN/deform-export --root="$OUT/extra25" --repo_id=local/extra25 --seed=60 \
  --episodes=25 --val_episodes=0 --frames=false $SIM
[ -f "$OUT/extra150/meta/info.json" ] || $BIN/deform-export --root="$OUT/extra150" --repo_id=local/extra150 --seed=85 \
  --episodes=150 --val_episodes=0 --frames=false --workers=2 $SIM
[ -f "$OUT/data6g/meta/info.json" ] || $BIN/deform-export --root="$OUT/data6g" --repo_id=local/data6g --episodes=30 \
  --val_episodes=5 --grips=6 --frames=false --workers=2 $SIM
[ -f "$OUT/data210/meta/info.json" ] || $BIN/python -c "from eval.collect import append_episodes; \
  append_episodes('$OUT/data60', '$OUT/extra150', '$OUT/data210', {'offline': 'random episodes, seeds 85-234'})"
[ -f "$OUT/extra290/meta/info.json" ] || $BIN/deform-export --root="$OUT/extra290" --repo_id=local/extra290 --seed=235 \
  --episodes=290 --val_episodes=0 --frames=false --workers=2 $SIM
[ -f "$OUT/data500/meta/info.json" ] || $BIN/python -c "from eval.collect import append_episodes; \
  append_episodes('$OUT/data210', '$OUT/extra290', '$OUT/data500', {'offline': 'random episodes, seeds 235-524'})"
[ -f "$OUT/data60_d4/meta/info.json" ] || $BIN/deform-augment --root="$OUT/data60" --output_root="$OUT/data60_d4"
[ -f "$OUT/data6g_d4/meta/info.json" ] || $BIN/deform-augment --root="$OUT/data6g" --output_root="$OUT/data6g_d4"
[ -f "$OUT/data500_d4/meta/info.json" ] || $BIN/deform-augment --root="$OUT/data500" --output_root="$OUT/data500_d4"
[ -f "$OUT/data85/meta/info.json" ] || $BIN/python -c "from eval.collect import append_episodes; \
  append_episodes('$OUT/data60', '$OUT/extra25', '$OUT/data85', {'offline': 'random episodes, seeds 60-84'})"
[ -f "$OUT/extra25b/meta/info.json" ] || $BIN/deform-export --root="$OUT/extra25b" --repo_id=local/extra25b --seed=85 \
  --episodes=25 --val_episodes=0 --frames=false $SIM  # data110's (session 53)
[ -f "$OUT/data110/meta/info.json" ] || $BIN/python -c "from eval.collect import append_episodes; \
  append_episodes('$OUT/data85', '$OUT/extra25b', '$OUT/data110', {'offline': 'random episodes, seeds 85-109'})"

train() {  # train NAME SEED DATA [flags]
  local run="$OUT/train/$1_s$2"
  [ -e "$run/checkpoints/last/pretrained_model/model.safetensors" ] && return
  rm -rf "$run"
  local epochs=--epochs=10  # the default length, unless the row gives --steps
  [[ " ${*:4} " == *" --steps="* ]] && epochs=
  $BIN/deform-train --dataset.repo_id=local/$(basename "$3") --dataset.root="$3" --output_dir="$run" $epochs \
    --batch_size=8 --seed="$2" $MODEL "${@:4}"
}
evaluate() {  # evaluate NAME [TAG FLAGS...]: the 3 seeds on both suites, on the baselines' goals
  local name=$1 tag=${2:-$1}
  [ -f "$OUT/eval_$tag/ood/results.json" ] && return
  $BIN/deform-eval --policy.path="$OUT/train/${name}_s0,$OUT/train/${name}_s1,$OUT/train/${name}_s2" --goals.suite=both \
    --goals.path="$OUT/eval_baselines" --baselines=false --update_cards=false --output_dir="$OUT/eval_$tag" "${@:3}"
}
evaluate_ood() {  # evaluate_ood NAME TAG FLAGS...: the 3 seeds on the ood suite only, on the baselines' goals
  [ -f "$OUT/eval_$2/ood/results.json" ] && return
  $BIN/deform-eval --policy.path="$OUT/train/${1}_s0,$OUT/train/${1}_s1,$OUT/train/${1}_s2" --goals.suite=ood \
    --goals.path="$OUT/eval_baselines/ood/goals" --baselines=false --update_cards=false --output_dir="$OUT/eval_$2/ood" "${@:3}"
}
[ -f "$OUT/eval_baselines/ood/results.json" ] || $BIN/deform-eval --goals.suite=both --random.draws=2 \
  --output_dir="$OUT/eval_baselines" $SIM
for s in 0 1 2; do
  train base $s "$OUT/data60"
  train ms $s "$OUT/data60" --policy.multistep_weight=1.0
  train last $s "$OUT/data60" --policy.temporal_anchor=last
  train ctl $s "$OUT/data85"
  train px196 $s "$OUT/data60" --policy.encoder_input_size=196
  train d210 $s "$OUT/data210"
  train e30 $s "$OUT/data60" --epochs=30
  train px196e30 $s "$OUT/data60" --policy.encoder_input_size=196 --epochs=30
  train g6px196 $s "$OUT/data6g" --policy.encoder_input_size=196
  train d210px196 $s "$OUT/data210" --policy.encoder_input_size=196
  train d500px196 $s "$OUT/data500" --policy.encoder_input_size=196 --epochs=6
  train d500px196e10 $s "$OUT/data500" --policy.encoder_input_size=196
  train d4px196 $s "$OUT/data60_d4" --policy.encoder_input_size=196 --epochs=3.75  # 750 steps
  train g6d4px196 $s "$OUT/data6g_d4" --policy.encoder_input_size=196 --steps=750  # d4px196's steps
  train d4px196st1500 $s "$OUT/data60_d4" --policy.encoder_input_size=196 --epochs=7.5 --save_freq=500
  train d4px196st3000 $s "$OUT/data60_d4" --policy.encoder_input_size=196 --epochs=15 --save_freq=1000
  train d4ms $s "$OUT/data60_d4" --policy.encoder_input_size=196 --epochs=3.75 --policy.multistep_weight=1.0
  train d4px196lr1e3 $s "$OUT/data60_d4" --policy.encoder_input_size=196 --epochs=3.75 --policy.optimizer_lr=1e-3
  train d4w384 $s "$OUT/data60_d4" --policy.encoder_input_size=196 --epochs=3.75 $WIDE
  train d4w384lr1e3 $s "$OUT/data60_d4" --policy.encoder_input_size=196 --epochs=3.75 $WIDE --policy.optimizer_lr=1e-3
  train d4w384st1500 $s "$OUT/data60_d4" --policy.encoder_input_size=196 --epochs=7.5 --save_freq=500 $WIDE
  train d500d4px196st1500 $s "$OUT/data500_d4" --policy.encoder_input_size=196 --steps=1500 --save_freq=500
  train d500d4px196st2450 $s "$OUT/data500_d4" --policy.encoder_input_size=196 --steps=2450 --save_freq=500
  [ -f "$OUT/data_r1_s$s/meta/info.json" ] || $BIN/deform-collect --policy.path="$OUT/train/base_s$s" \
    --dataset.root="$OUT/data60" --output_root="$OUT/data_r1_s$s" --goals.num=25
  train dagger $s "$OUT/data_r1_s$s"
done
# On-policy data with today's planner (session 51): d4px196_s0 plans 25 collection goals as the d4 rows are evaluated
# (the 50-window prior, 4 kept, 20 steps); its executed plans + data60 (11.5 min) against data85 (25 random episodes
# instead, the same 11.5 min), each with its 7 moved copies, 750 steps as d4px196
[ -f "$OUT/data_op/meta/info.json" ] || $BIN/deform-collect --policy.path="$OUT/train/d4px196_s0" \
  --dataset.root="$OUT/data60" --output_root="$OUT/data_op" --goals.num=25 $P50 --plan.keep_elites=4 \
  --plan.grad_steps=20 --plan.grad_lr=0.02
[ -f "$OUT/data_op_d4/meta/info.json" ] || $BIN/deform-augment --root="$OUT/data_op" --output_root="$OUT/data_op_d4"
[ -f "$OUT/data85_d4/meta/info.json" ] || $BIN/deform-augment --root="$OUT/data85" --output_root="$OUT/data85_d4"
train_onpolicy() {  # train_onpolicy NAME DATA: d4px196's recipe (196 px, 750 steps), the 3 seeds
  for s in 0 1 2; do train "$1" $s "$2" --policy.encoder_input_size=196 --steps=750; done
}
train_onpolicy d4op "$OUT/data_op_d4"
train_onpolicy d4ctl "$OUT/data85_d4"
for pair in d4op:data_op:data_op2 d4ctl:data85:data_ctlp; do  # each model's own plans of 25 new goals; session 52
  IFS=: read -r name src dst <<< "$pair"
  [ -f "$OUT/$dst/meta/info.json" ] || $BIN/deform-collect --policy.path="$OUT/train/${name}_s0" \
    --dataset.root="$OUT/$src" --output_root="$OUT/$dst" --goals.num=25 --goals.seed_base=500025 $P50 \
    --plan.keep_elites=4 --plan.grad_steps=20 --plan.grad_lr=0.02
done
# DAgger's second round against as much random data (15.4 min each), the same recipe; session 53
[ -f "$OUT/data_op2_d4/meta/info.json" ] || $BIN/deform-augment --root="$OUT/data_op2" --output_root="$OUT/data_op2_d4"
[ -f "$OUT/data110_d4/meta/info.json" ] || $BIN/deform-augment --root="$OUT/data110" --output_root="$OUT/data110_d4"
train_onpolicy d4op2 "$OUT/data_op2_d4"
train_onpolicy d4c110 "$OUT/data110_d4"
for name in base ms ctl dagger last px196 d210; do evaluate $name; done
for name in base px196; do
  evaluate $name ${name}_c64x30 --plan.samples=64 --plan.iterations=30 --plan.elites=16 --plan.label=c64x30
done
evaluate base base_mean --plan.pick=mean --plan.label=mean
evaluate px196 px196_mpc --mpc=true --plan.label=mpc
evaluate px196 px196_c16x5 --plan.samples=16 --plan.iterations=5 --plan.label=c16x5  # the oracles' budget
evaluate px196 px196_prior --plan.prior=true --plan.label=prior
evaluate px196 px196_prior_mpc --plan.prior=true --mpc=true --plan.label=prior_mpc
evaluate base base_prior --plan.prior=true --plan.label=prior
evaluate base base_dec --plan.cost_space=decoded --plan.label=dec
evaluate px196 px196_dec --plan.cost_space=decoded --plan.label=dec
evaluate px196 px196_prior_c64x30 --plan.prior=true --plan.samples=64 --plan.iterations=30 --plan.elites=16 \
  --plan.label=prior_c64x30
evaluate e30 e30_prior --plan.prior=true --plan.label=prior  # against base_prior
evaluate px196e30 px196e30_prior --plan.prior=true --plan.label=prior  # against px196_prior
evaluate px196 px196_prior_joint --plan.prior=true --plan.joint=true  # one plan scored by the 3 seeds
evaluate px196e30 px196e30_prior_joint --plan.prior=true --plan.joint=true
evaluate d210 d210_prior --plan.prior=true --plan.label=prior  # 200 training windows as proposals; against base_prior
evaluate g6px196 g6px196_prior --plan.prior=true --plan.label=prior  # against px196_prior
evaluate d210px196 d210px196_prior --plan.prior=true --plan.label=prior  # against px196_prior
evaluate d500px196 d500px196_prior --plan.prior=true --plan.label=prior  # against d210px196_prior
evaluate d500px196 d500px196_joint --plan.prior=true --plan.joint=true  # against d500px196_prior
evaluate d500px196e10 d500px196e10_prior --plan.prior=true --plan.label=prior  # against d500px196_prior
evaluate d500px196 d500px196_prior_c64x30 --plan.prior=true --plan.samples=64 --plan.iterations=30 --plan.elites=16 \
  --plan.label=prior_c64x30  # against d500px196_prior
evaluate d4px196 d4px196_prior --plan.prior=true --plan.label=prior  # against px196e30_prior (the same 750 steps)
evaluate d4px196 d4px196p50_prior $P50 \
  --plan.label=prior50  # the same model proposing only the 50 unmoved windows: the model, not the proposals
evaluate d4px196st1500 d4px196st1500_prior $P50 --plan.label=prior50  # against d4px196p50_prior
evaluate d4px196st3000 d4px196st3000_prior $P50 --plan.label=prior50  # against d4px196st1500_prior and d4px196p50_prior
evaluate d4px196 d4px196p50_mpc $P50 --mpc=true --plan.label=prior50_mpc  # against d4px196p50_prior
evaluate d4px196 d4px196p50keep4_prior $P50 --plan.keep_elites=4 --plan.label=prior50keep4  # against d4px196p50_prior
for it in 10 40 80; do  # elite reuse's search budget: against d4px196p50keep4_prior (session 22)
  evaluate d4px196 d4px196p50keep4i${it}_prior $P50 --plan.keep_elites=4 --plan.iterations=$it --plan.label=prior50keep4i$it
done
evaluate d4px196 d4px196p50keep2_prior $P50 --plan.keep_elites=2 --plan.label=prior50keep2  # against d4px196p50keep4_prior
evaluate d4px196st1500 d4px196st1500keep4_prior $P50 --plan.keep_elites=4 \
  --plan.label=prior50keep4  # against d4px196st1500_prior (classic) and d4px196p50keep4_prior (750 steps); session 29
evaluate d500d4px196st1500 d500d4px196st1500keep4_prior $P50 --plan.keep_elites=4 \
  --plan.label=prior50keep4  # against d4px196st1500keep4_prior: 490 simulated episodes instead of 50; session 32
evaluate d500d4px196st1500 d500d4px196st1500_prior --plan.prior=true --plan.keep_elites=0 \
  --plan.label=prior  # its own 490 windows proposed, classic CEM (as d500px196_prior); session 32
evaluate d500d4px196st1500 d500d4px196st1500keep4own_prior --plan.prior=true --plan.keep_elites=4 \
  --plan.label=priorkeep4  # the same, 4 elites kept; session 32
evaluate d500d4px196st2450 d500d4px196st2450keep4_prior $P50 --plan.keep_elites=4 \
  --plan.label=prior50keep4  # against d500d4px196st1500keep4_prior: 2450 steps instead of 1500; session 33
evaluate d500d4px196st2450 d500d4px196st2450_prior --plan.prior=true --plan.keep_elites=0 \
  --plan.label=prior  # its own 490 windows, classic; against d500d4px196st1500_prior; session 33
# gradient steps on CEM's plan (--plan.grad_steps, the default since 2026-12-22): against the same search without
# them (d4px196p50keep4_prior, d500d4px196st2450keep4_prior), and 16 x 40 on the 10x model; session 34
evaluate d4px196 d4px196p50keep4gd20_prior $P50 --plan.keep_elites=4 --plan.grad_steps=20 --plan.grad_lr=0.02 \
  --plan.label=prior50keep4gd20
evaluate d4px196 d4px196p50keep4gd20lr05_prior $P50 --plan.keep_elites=4 --plan.grad_steps=20 --plan.grad_lr=0.05 \
  --plan.label=prior50keep4gd20lr05
for gd in 20 40; do
  evaluate d500d4px196st2450 d500d4px196st2450keep4gd${gd}_prior $P50 --plan.keep_elites=4 --plan.grad_steps=$gd \
    --plan.grad_lr=0.02 --plan.label=prior50keep4gd$gd
done
evaluate d500d4px196st2450 d500d4px196st2450keep4i40_prior $P50 --plan.keep_elites=4 --plan.iterations=40 \
  --plan.label=prior50keep4i40
evaluate d500d4px196st2450 d500d4px196st2450gd20_prior --plan.prior=true --plan.keep_elites=0 --plan.grad_steps=20 \
  --plan.grad_lr=0.02 --plan.label=priorgd20  # its own 490 windows, classic; against d500d4px196st2450_prior
# gradient steps from CEM's plan and its next 3 last elites (--plan.grad_starts=4), against one start (the gd20 rows),
# and the 10x model's own 490 windows with 4 elites kept and the steps; session 35
evaluate d4px196 d4px196p50keep4gd20s4_prior $P50 --plan.keep_elites=4 --plan.grad_steps=20 --plan.grad_lr=0.02 \
  --plan.grad_starts=4 --plan.label=prior50keep4gd20s4
evaluate d500d4px196st2450 d500d4px196st2450keep4gd20s4_prior $P50 --plan.keep_elites=4 --plan.grad_steps=20 \
  --plan.grad_lr=0.02 --plan.grad_starts=4 --plan.label=prior50keep4gd20s4
evaluate d500d4px196st2450 d500d4px196st2450keep4gd20own_prior --plan.prior=true --plan.keep_elites=4 --plan.grad_steps=20 \
  --plan.grad_lr=0.02 --plan.label=priorkeep4gd20  # against d500d4px196st2450gd20_prior (classic)
# fresh goals, never evaluated before (goals 15-29 of each suite: seeds 3,000,015-3,000,029 and 1,000,015-1,000,029),
# with and without the gradient steps on both models: does session 34's default hold on goals it was not chosen on?
F="$OUT/fresh_baselines"
[ -f "$F/in_horizon/results.json" ] || $BIN/deform-eval --goals.min_grips=3 --goals.max_grips=3 --goals.seed_base=3000015 \
  --goals.num=15 --random.draws=2 --output_dir="$F/in_horizon" $SIM
[ -f "$F/ood/results.json" ] || $BIN/deform-eval --goals.min_grips=4 --goals.max_grips=6 --goals.seed_base=1000015 \
  --goals.num=15 --random.draws=2 --output_dir="$F/ood" $SIM
fresh() {  # fresh NAME TAG FLAGS...: the 3 seeds on the fresh goals of each suite
  for suite in in_horizon ood; do
    [ -f "$OUT/fresh_$2/$suite/results.json" ] && continue
    $BIN/deform-eval --policy.path="$OUT/train/${1}_s0,$OUT/train/${1}_s1,$OUT/train/${1}_s2" --goals.path="$F/$suite/goals" \
      --baselines=false --update_cards=false --output_dir="$OUT/fresh_$2/$suite" "${@:3}"
  done
}
for gd in 0 20; do
  fresh d4px196 d4px196p50keep4gd$gd $P50 --plan.keep_elites=4 --plan.grad_steps=$gd --plan.grad_lr=0.02 \
    --plan.label=prior50keep4gd$gd
  fresh d500d4px196st2450 d500d4px196st2450keep4gd$gd $P50 --plan.keep_elites=4 --plan.grad_steps=$gd --plan.grad_lr=0.02 \
    --plan.label=prior50keep4gd$gd
done
fresh d4px196lr1e3 d4px196lr1e3p50keep4gd20 $P50 --plan.keep_elites=4 --plan.grad_steps=20 --plan.grad_lr=0.02 \
  --plan.label=prior50keep4gd20lr1e3  # against fresh_d4px196p50keep4gd20; session 49
for name in d4w384 d4w384lr1e3; do  # the same pair at the paper's width; session 50
  fresh $name ${name}p50keep4gd20 $P50 --plan.keep_elites=4 --plan.grad_steps=20 --plan.grad_lr=0.02 \
    --plan.label=prior50keep4gd20$name
done
for name in d4op d4ctl d4op2 d4c110; do  # on-policy data against as much random data, fresh goals; sessions 51, 53
  fresh $name ${name}p50keep4gd20 $P50 --plan.keep_elites=4 --plan.grad_steps=20 --plan.grad_lr=0.02 \
    --plan.label=prior50keep4gd20$name
done
for name in d4px196 d500d4px196st2450; do  # 40 steps on the fresh goals; the 50-episode model also on the study's
  fresh $name ${name}keep4gd40 $P50 --plan.keep_elites=4 --plan.grad_steps=40 --plan.grad_lr=0.02 --plan.label=prior50keep4gd40
done
evaluate d4px196 d4px196p50keep4gd40_prior $P50 --plan.keep_elites=4 --plan.grad_steps=40 --plan.grad_lr=0.02 \
  --plan.label=prior50keep4gd40
# robust gradient steps (--plan.grad_noise: descend and choose by the mean cost over 4 fixed perturbations of the
# grips, std 0.03 / 0.1), against the plain steps (d4px196p50keep4gd20_prior); sessions 36 and 40
evaluate d4px196 d4px196p50keep4gd20n03_prior $P50 --plan.keep_elites=4 --plan.grad_steps=20 --plan.grad_lr=0.02 \
  --plan.grad_noise=0.03 --plan.grad_draws=4 --plan.label=prior50keep4gd20n03
evaluate d4px196 d4px196p50keep4gd20n10_prior $P50 --plan.keep_elites=4 --plan.grad_steps=20 --plan.grad_lr=0.02 \
  --plan.grad_noise=0.1 --plan.grad_draws=4 --plan.label=prior50keep4gd20n10
evaluate d4px196 d4px196p50keep4gd20mpc_prior $P50 --plan.keep_elites=4 --plan.grad_steps=20 --plan.grad_lr=0.02 \
  --mpc=true --plan.label=prior50keep4gd20_mpc  # MPC on top of the steps: against d4px196p50keep4gd20_prior; session 42
evaluate d4px196 d4px196p50keep4gd20mpch_prior $P50 --plan.keep_elites=4 --plan.grad_steps=20 --plan.grad_lr=0.02 \
  --mpc=true --mpc_history=true --plan.label=prior50keep4gd20_mpch  # replans from the history; session 43
evaluate d4px196 d4px196p50keep4gd20mpchw_prior $P50 --plan.keep_elites=4 --plan.grad_steps=20 --plan.grad_lr=0.02 \
  --mpc=true --mpc_history=true --mpc_warm_start=true --plan.label=prior50keep4gd20_mpchw  # + warm start; session 43
evaluate d4px196 d4px196p50keep4gd20ps1_prior $P50 --plan.keep_elites=4 --plan.grad_steps=20 --plan.grad_lr=0.02 \
  --plan.seed=1 --plan.label=prior50keep4gd20ps1  # open loop at another planner seed: CEM's own spread; session 43
# Session 44: classic CEM (keep 0) against elite reuse (keep 4), both with the steps, at planner seeds 0 and 1 under
# one label each (eval.quality counts a planner seed as one more run: 3 x 2 runs per configuration); and MPC from the
# history planned for all goals in one CEM call per grip (deform-eval's MPC since 6d790f4: its first plan is open loop's)
for seed in 0 1; do
  evaluate d4px196 d4px196p50keep0gd20ps${seed}_prior $P50 --plan.keep_elites=0 --plan.grad_steps=20 --plan.grad_lr=0.02 \
    --plan.seed=$seed --plan.label=prior50keep0gd20
done
evaluate d4px196 d4px196p50keep4gd20ps1b_prior $P50 --plan.keep_elites=4 --plan.grad_steps=20 --plan.grad_lr=0.02 \
  --plan.seed=1 --plan.label=prior50keep4gd20  # the same label as d4px196p50keep4gd20_prior (seed 0)
evaluate d4px196 d4px196p50keep4gd20mpchb_prior $P50 --plan.keep_elites=4 --plan.grad_steps=20 --plan.grad_lr=0.02 \
  --mpc=true --mpc_history=true --plan.label=prior50keep4gd20_mpchb  # against d4px196p50keep4gd20_prior
evaluate d4px196 d4px196p50keep4gd20mpchbps1_prior $P50 --plan.keep_elites=4 --plan.grad_steps=20 --plan.grad_lr=0.02 \
  --mpc=true --mpc_history=true --plan.seed=1 --plan.label=prior50keep4gd20_mpchb  # against keep4gd20ps1b; session 45
evaluate_ood d4px196 d4px196p50keep4gd20mpchbg6_prior $P50 --plan.keep_elites=4 --plan.grad_steps=20 --plan.grad_lr=0.02 \
  --mpc=true --mpc_history=true --mpc_grips=6 --plan.label=prior50keep4gd20_mpchb_g6  # 6 grips toward 4-6-grip goals; session 46
P6G="--plan.prior=true --plan.prior_dataset=$OUT/data6g"  # data6g's 100 windows of 3 grips (4 per 6-grip episode)
evaluate g6d4px196 g6d4px196p100keep4gd20_prior $P6G --plan.keep_elites=4 --plan.grad_steps=20 --plan.grad_lr=0.02 \
  --plan.label=prior100keep4gd20  # deeper episodes, open loop: against d4px196p50keep4gd20_prior; session 47
evaluate_ood g6d4px196 g6d4px196p100keep4gd20mpchbg6_prior $P6G --plan.keep_elites=4 --plan.grad_steps=20 --plan.grad_lr=0.02 \
  --mpc=true --mpc_history=true --mpc_grips=6 --plan.label=prior100keep4gd20_mpchb_g6  # against the two rows above
evaluate d4px196 d4px196p50keep4gd20sum_prior $P50 --plan.keep_elites=4 --plan.grad_steps=20 --plan.grad_lr=0.02 \
  --plan.cost=sum --plan.label=prior50keep4gd20sum  # every step's cost, open loop: against d4px196p50keep4gd20_prior
evaluate_ood d4px196 d4px196p50keep4gd20summpchbg6_prior $P50 --plan.keep_elites=4 --plan.grad_steps=20 --plan.grad_lr=0.02 \
  --plan.cost=sum --mpc=true --mpc_history=true --mpc_grips=6 --plan.label=prior50keep4gd20sum_mpchb_g6  # vs ...mpchbg6
evaluate d4px196lr1e3 d4px196lr1e3p50keep4gd20_prior $P50 --plan.keep_elites=4 --plan.grad_steps=20 --plan.grad_lr=0.02 \
  --plan.label=prior50keep4gd20lr1e3  # peak lr 1e-3 in training: against d4px196p50keep4gd20_prior; session 49
for name in d4w384 d4w384lr1e3; do  # the same pair at the paper's width; session 50
  evaluate $name ${name}p50keep4gd20_prior $P50 --plan.keep_elites=4 --plan.grad_steps=20 --plan.grad_lr=0.02 \
    --plan.label=prior50keep4gd20$name
done
for name in d4op d4ctl d4op2 d4c110; do  # on-policy data against as much random data (11.5 / 15.4 min); sessions 51, 53
  evaluate $name ${name}p50keep4gd20_prior $P50 --plan.keep_elites=4 --plan.grad_steps=20 --plan.grad_lr=0.02 \
    --plan.label=prior50keep4gd20$name
done
for mpc in false true; do  # the same without the steps, ood only: is MPC's ood loss the shrinking horizon? session 42
  evaluate_ood d4px196 d4px196p50keep4gd0mpc${mpc}_prior $P50 --plan.keep_elites=4 --plan.grad_steps=0 --mpc=$mpc \
    --plan.label=prior50keep4gd0mpc$mpc
done
evaluate d4ms d4ms_prior $P50 --plan.label=ms_prior50  # against d4px196p50_prior
evaluate d4w384 d4w384_prior $P50 --plan.label=prior50  # against d4px196p50_prior (the same 750 steps)
evaluate d4w384st1500 d4w384st1500_prior $P50 --plan.label=prior50  # against d4w384_prior and d4px196st1500_prior
for name in d210px196 d500px196; do  # no search: execute the training window the model ranks best
  evaluate $name ${name}_retrieval --plan.prior=true --plan.iterations=0 --plan.label=retrieval
done
evaluate_ood g6px196 g6px196_h6 --plan.prior=true --plan.horizon=6 --plan.label=h6  # 6 grips toward 4-6-grip goals
# which cost ranks the training data's shapes like the Chamfer distance (no planning; minutes)
$BIN/python benchmarks/latent_cost_alignment.py "$OUT/data60" "$OUT/eval_baselines/in_horizon/goals" \
  "$OUT/eval_baselines/ood/goals" --checkpoint "$OUT/train/px196_s0" --checkpoint "$OUT/train/base_s0" \
  --out "$OUT/cost_alignment.json" | tee "$OUT/cost_alignment.md"
# the same ranking by a metric fitted to the Chamfer distances of the copies' 1,600 states (session 29)
$BIN/python benchmarks/latent_cost_alignment.py "$OUT/data60_d4" "$OUT/eval_baselines/in_horizon/goals" \
  "$OUT/eval_baselines/ood/goals" --checkpoint "$OUT/train/d4px196_s0" --fit_metric 1500 \
  --out "$OUT/cost_alignment_fitted.json" | tee "$OUT/cost_alignment_fitted.md"
for data in data210 data500; do  # the retrieval bound: the data's closest recorded shape by the true Chamfer distance
  $BIN/python benchmarks/latent_cost_alignment.py "$OUT/$data" "$OUT/eval_baselines/in_horizon/goals" \
    "$OUT/eval_baselines/ood/goals" --out "$OUT/retrieval_$data.json" | tee "$OUT/retrieval_$data.md"
done
# the model or the search? The model's latent cost of no-op, the goal's true grips and the executed plan
for pair in px196:px196_prior d210px196:d210px196_prior d500px196:d500px196_prior d500px196:d500px196_prior_c64x30 \
    d500px196e10:d500px196e10_prior px196e30:px196e30_prior d4px196:d4px196_prior \
    d4px196st3000:d4px196st3000_prior d4w384:d4w384_prior d4w384st1500:d4w384st1500_prior \
    d4op:d4opp50keep4gd20_prior d4ctl:d4ctlp50keep4gd20_prior d4op2:d4op2p50keep4gd20_prior \
    d4c110:d4c110p50keep4gd20_prior; do  # run:evaluation
  name=${pair%%:*} tag=${pair##*:}
  for suite in in_horizon ood; do
    $BIN/python benchmarks/latent_cost_diagnostic.py "$OUT/eval_$tag/$suite" "$OUT/train/${name}_s"{0,1,2} \
      --goals "$OUT/eval_baselines/$suite/goals" | tee "$OUT/diagnostic_${tag}_$suite.md"
  done
done
# Is the model right where its planner goes? The open-loop error on unseen planned episodes against unseen random ones:
# d4px196 on d4px196_s0's plans (data_op) and 25 random episodes (data85), session 51; d4op / d4ctl on their own
# seed 0's plans of 25 new goals (data_op2, data_ctlp), session 52
M="$OUT/train/d4px196_s0 $OUT/train/d4px196_s1 $OUT/train/d4px196_s2"
for data in data_op data85; do
  $BIN/python benchmarks/prediction_accuracy.py "$OUT/$data" $M --episodes 60:85 --per_grip \
    --plot "$OUT/prediction_$data.png" | tee "$OUT/prediction_$data.md"
done
M=$(echo "$OUT"/train/d4{op,ctl}_s{0,1,2})
for data in data_op2 data_ctlp; do
  $BIN/python benchmarks/prediction_accuracy.py "$OUT/$data" $M --episodes 85:110 --per_grip \
    --plot "$OUT/prediction_$data.png" | tee "$OUT/prediction_$data.md"
done
$BIN/python benchmarks/prediction_accuracy.py "$OUT/data60" $M --split val --per_grip \
  | tee "$OUT/prediction_data60_val_d4opctl.md"  # random episodes neither saw (data60's val split)
M=$(echo "$OUT"/train/d4{op2,c110}_s{0,1,2})  # session 53: on d4ctl_s0's plans, which neither saw, and on random grips
$BIN/python benchmarks/prediction_accuracy.py "$OUT/data_ctlp" $M --episodes 85:110 --per_grip \
  --plot "$OUT/prediction_data_ctlp_d4op2c110.png" | tee "$OUT/prediction_data_ctlp_d4op2c110.md"
$BIN/python benchmarks/prediction_accuracy.py "$OUT/data60" $M --split val --per_grip \
  | tee "$OUT/prediction_data60_val_d4op2c110.md"
# The physics oracle (16 x 5 on the first 5 goals of each suite; 16 x 20 on 2 in-horizon goals) and
# the precision curve: ~4 min per goal at 16 x 5 and ~20 min at 16 x 20 here (2 threads, 16 scenes).
# Classic CEM (--keep_elites 0), as measured: the oracle keeps every elite by default since 2026-12-20.
G=$OUT/eval_baselines
$BIN/python benchmarks/oracle_bound.py "$G/in_horizon/goals" "$G/ood/goals" --num 5 --iterations 5 --threads 2 \
  --keep_elites 0 --out "$OUT/oracle_16x5.json"
$BIN/python benchmarks/oracle_bound.py "$G/in_horizon/goals" --num 2 --iterations 20 --threads 2 --keep_elites 0 --out "$OUT/oracle_16x20.json"
# perfect dynamics, px196_s0's own cost (its latent cost of the true rendered images), 16 x 5
$BIN/python benchmarks/oracle_bound.py "$G/in_horizon/goals" --num 5 --iterations 5 --threads 2 \
  --latent_cost "$OUT/train/px196_s0" --keep_elites 0 --out "$OUT/oracle_latent_px196s0.json"
$BIN/python benchmarks/oracle_bound.py "$G/in_horizon/goals" --num 5 --iterations 5 --threads 2 --image_cost \
  --keep_elites 0 --out "$OUT/oracle_image.json"  # perfect dynamics, the pixel MSE of the true images
$BIN/python benchmarks/oracle_bound.py "$G/in_horizon/goals" --num 5 --iterations 5 --threads 2 --height_cost \
  --keep_elites 0 --out "$OUT/oracle_height.json"  # perfect dynamics, the MSE of the true height maps (a depth camera)
# The oracle with elite reuse (its default since 2026-12-20, as the planner's; session 30): from the centre at
# 16 x 5 on the first 5 + 5 goals, and with the data prior at 16 x 20 on the first 5 + 5 goals too (~32 min per
# goal on 1 thread; measured in two parts, goals 0-2 / 0-1 in session 30 and the rest with `--start` in session
# 31: every goal's search starts from the same seed, so the parts equal one run); the classic figures are the
# keep_elites 0 rows above.
$BIN/python benchmarks/oracle_bound.py "$G/in_horizon/goals" "$G/ood/goals" --num 5 --iterations 5 --threads 1 \
  --out "$OUT/oracle_16x5_keepall.json"
$BIN/python benchmarks/oracle_bound.py "$G/in_horizon/goals" --num 5 --iterations 20 --threads 1 --prior "$OUT/data60" \
  --out "$OUT/oracle_16x20prior_keepall_ih.json"
$BIN/python benchmarks/oracle_bound.py "$G/ood/goals" --num 5 --iterations 20 --threads 1 --prior "$OUT/data60" \
  --out "$OUT/oracle_16x20prior_keepall_ood.json"
# the same search run on to 26 iterations on in-horizon 3-4 (session 31): its first 20 equal the runs above
$BIN/python benchmarks/oracle_bound.py "$G/in_horizon/goals" --start 3 --num 2 --iterations 26 --threads 1 \
  --prior "$OUT/data60" --out "$OUT/oracle_16x26prior_keepall_ih34.json"
for suite in in_horizon ood; do
  $BIN/python benchmarks/precision_curve.py "$G/$suite/goals" --num 15 --draws 2 --levels 0.025 0.05 0.1 0.15 0.3 \
    --threads 2 | tee "$OUT/precision_$suite.md"
done
$BIN/python -m eval.quality "$OUT"/eval_baselines/*/results.json \
  "$OUT"/eval_{base,ms,ctl,dagger,last,px196,d210,base_c64x30,px196_c64x30,base_mean,px196_mpc,px196_c16x5,px196_prior,px196_prior_mpc,base_prior,base_dec,px196_dec,px196_prior_c64x30,e30_prior,px196e30_prior,px196_prior_joint,px196e30_prior_joint,d210_prior,d210px196_prior,d500px196_prior,d500px196_joint,d500px196e10_prior,d500px196_prior_c64x30,d4px196_prior,d4px196p50_prior,d4px196st1500_prior,d4px196st3000_prior,d4ms_prior,d4w384_prior,d4w384st1500_prior,d4px196p50_mpc,d4px196p50keep4_prior,d4px196p50keep4i{10,40,80}_prior,d4px196p50keep2_prior,d4px196st1500keep4_prior,d210px196_retrieval,d500px196_retrieval,g6px196_prior,g6px196_h6}/*/results.json \
  "$OUT/oracle_16x5.json" | tee "$OUT/quality.md"
$BIN/python -m eval.quality "$OUT"/eval_baselines/*/results.json "$OUT"/eval_{d4px196p50keep4,d4px196st1500keep4}_prior/*/results.json \
  "$OUT"/oracle_16x5_keepall.json "$OUT"/oracle_16x20prior_keepall_{ih,ood}.json --per_goal | tee "$OUT/quality_oracle_keepall.md"
$BIN/python -m eval.quality "$OUT"/eval_baselines/*/results.json \
  "$OUT"/eval_{d4px196st1500keep4,d500d4px196st1500keep4,d500d4px196st1500,d500d4px196st1500keep4own}_prior/*/results.json \
  "$OUT"/eval_d500d4px196st2450{keep4,}_prior/*/results.json \
  "$OUT"/oracle_16x20prior_keepall_{ih,ood}.json | tee "$OUT/quality_d500d4.md"  # sessions 32-33
$BIN/python -m eval.quality "$OUT"/eval_baselines/*/results.json \
  "$OUT"/eval_{d4px196p50keep4,d4px196p50keep4gd20,d4px196p50keep4gd20lr05}_prior/*/results.json \
  "$OUT"/eval_d500d4px196st2450{keep4,keep4gd20,keep4gd40,keep4i40,,gd20}_prior/*/results.json \
  "$OUT"/oracle_16x20prior_keepall_{ih,ood}.json | tee "$OUT/quality_grad_steps.md"  # session 34
$BIN/python -m eval.quality "$OUT"/eval_baselines/*/results.json \
  "$OUT"/eval_{d4px196p50keep4gd20,d4px196p50keep4gd20s4}_prior/*/results.json \
  "$OUT"/eval_d500d4px196st2450{keep4gd20,keep4gd20s4,gd20,keep4gd20own}_prior/*/results.json | tee "$OUT/quality_grad_starts.md"
$BIN/python -m eval.quality "$F"/*/results.json "$OUT"/fresh_*/*/results.json | tee "$OUT/quality_fresh.md"  # session 35
$BIN/python -m eval.quality "$OUT"/eval_baselines/*/results.json \
  "$OUT"/eval_d4px196p50keep4gd20{,n03,n10}_prior/*/results.json | tee "$OUT/quality_robust_steps.md"  # sessions 36, 40
$BIN/python -m eval.quality "$OUT"/eval_baselines/*/results.json \
  "$OUT"/eval_d4px196p50keep4gd20{,mpc}_prior/*/results.json "$OUT"/eval_d4px196p50keep4gd0mpc{false,true}_prior/*/results.json \
  | tee "$OUT/quality_mpc_steps.md"  # session 42
$BIN/python -m eval.quality "$OUT"/eval_baselines/*/results.json \
  "$OUT"/eval_d4px196p50keep4gd20{,mpc,mpch,mpchw,ps1}_prior/*/results.json | tee "$OUT/quality_mpc_history.md"  # session 43
$BIN/python -m eval.quality "$OUT"/eval_baselines/*/results.json \
  "$OUT"/eval_d4px196p50keep4gd20{,sum,mpchbg6,summpchbg6}_prior/*/results.json --per_grip \
  --per_grip_plot "$OUT/per_grip_cost.png" | tee "$OUT/quality_cost_sum.md"  # session 48
$BIN/python -m eval.quality "$OUT"/eval_baselines/*/results.json "$OUT"/eval_d4px196{,lr1e3}p50keep4gd20_prior/*/results.json \
  | tee "$OUT/quality_lr1e3.md"  # session 49; on the fresh goals: quality_fresh.md (fresh_d4px196lr1e3p50keep4gd20)
$BIN/python -m eval.quality "$OUT"/eval_baselines/*/results.json "$OUT"/eval_d4w384{,lr1e3}p50keep4gd20_prior/*/results.json \
  | tee "$OUT/quality_w384lr1e3.md"  # session 50
$BIN/python -m eval.quality "$OUT"/eval_baselines/*/results.json "$OUT"/eval_d4{px196,op,ctl}p50keep4gd20_prior/*/results.json \
  | tee "$OUT/quality_onpolicy.md"  # session 51
$BIN/python -m eval.quality "$OUT"/eval_baselines/*/results.json \
  "$OUT"/eval_d4{px196,op,ctl,op2,c110}p50keep4gd20_prior/*/results.json | tee "$OUT/quality_onpolicy2.md"  # session 53
