#!/usr/bin/env bash
# Rebuild the shipped variants: the training dataset, five trained checkpoints and their evaluation.
# Usage: tools/train_variants.sh [WORK_DIR]   (about 45 min on 2 CPU cores; deterministic at --threads 1)
set -euo pipefail
work="${1:-variants-build}"
steps="${STEPS:-4000}"
mkdir -p "$work"
copper-probe simulate "$work/train_ds" --tasks push_red_left lift_cube stack_red_on_blue touch_green \
  --episodes-per-task 20 --seed 7 --image-size cam_left_wrist=32x48 --image-size cam_right_wrist=32x48 \
  --masks --overwrite
train() { copper-probe train "$work/train_ds" --out "$work/$1" --variant "$1" --steps "$steps" --seed 0 --threads 1; }
# Two lanes, one core each.
(train full && train no_vision && train no_world) &
(train no_future && train no_future_no_vision) &
wait
copper-probe evaluate "$work"/{full,no_future,no_vision,no_future_no_vision,no_world} --rollouts 10 \
  --json "$work/evaluation.json"
# Ship what extraction needs (not the optimizer state under resume/).
dest="$(dirname "$0")/../copper_probe/assets/variants"
for v in full no_future no_vision no_future_no_vision no_world; do
  mkdir -p "$dest/$v"
  cp "$work/$v"/{config.json,model.safetensors,text_embeddings.safetensors,training.json} "$dest/$v/"
done
cp "$work/evaluation.json" "$dest/evaluation.json"
python "$(dirname "$0")/variants_build_md.py"
