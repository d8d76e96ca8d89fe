#!/usr/bin/env bash
# Rebuild the shipped variants from nothing: the training dataset, the five trained variants,
# the state-only reference, and their closed-loop study (which trains each variant a second time, --seed 1).
# Usage: tools/train_variants.sh [WORK_DIR]        (STEPS=8000 by default; deterministic at --threads 1)
# The defaults are the shipped recipe; each can be changed:
#   EPISODES=N       expert episodes per task (default 400)
#   WORLD_POOL=PX    train with --world-pool PX (default 2: each patch as the means of its 2x2 pixel cells;
#                    0 gives the fixed orthogonal pixel projection)
#   BLUE_SIZE=M      side in m of the blue block's base (default 0.08, the 8 cm slab; 0.04 is the 4 cm cube;
#                    simulate --blue-size)
#   ARM_START=R      where the arm starts: over | behind (simulate --arm-start; default over)
#   PUSH_MARK=0|1    draw the red block's start footprint in push_red_left (simulate --push-mark; default 1)
#   FINGER_WIDTH=M   width in m of each finger pad across the closing direction (simulate --finger-width; default
#                    0.05; the simulator's own default is 0.024)
#   TRAIN_FLAGS="…"  further copper-probe train flags for every variant
#                    (default "--state-dropout 0.5 --future-weight 0.1 --hold-world")
#   LANES=1|2        runs at a time, one core each (default 1). Every run maps its decoded views and held world
#                    tokens from WORK_DIR/cache (train --feature-cache: written by the first run, ~14 GB at 400
#                    episodes per task), so two runs share one copy in memory and LANES=2 fits in 24 GB.
# Every step is resumable: rerun the script after an interruption and each run continues from
# its last checkpoint (simulation is skipped once the dataset exists).
set -euo pipefail
export MUJOCO_GL="${MUJOCO_GL:-egl}"
work="${1:-variants-build}"
steps="${STEPS:-8000}"
episodes="${EPISODES:-400}"
pool="${WORLD_POOL:-2}"
blue="${BLUE_SIZE:-0.08}"
world=(--arm-start "${ARM_START:-over}" --finger-width "${FINGER_WIDTH:-0.05}")
[ "${PUSH_MARK:-1}" = 1 ] && world+=(--push-mark)
read -r -a extra <<< "${TRAIN_FLAGS---state-dropout 0.5 --future-weight 0.1 --hold-world}"
here="$(cd "$(dirname "$0")" && pwd)"
mkdir -p "$work"
if [ ! -f "$work/train_ds/simulation.json" ]; then
  # $episodes episodes per task; the arm executes the expert's commands plus seeded 1 cm offsets
  # (noise injection) while the recorded actions stay the expert's, so the data show how to
  # recover from states a policy's own errors lead to. Lossless PNG frames, so training sees
  # exactly what the closed loop renders.
  copper-probe simulate "$work/train_ds" --episodes-per-task "$episodes" --seed 7 \
    --image-size cam_high=112x128 --image-size cam_left_wrist=48x64 --image-size cam_right_wrist=48x64 \
    --image --action-noise 0.01 --workers 2 --masks --blue-size "$blue" "${world[@]}" --overwrite
fi
train() {  # VARIANT [STEPS]
  copper-probe train "$work/train_ds" --out "$work/$1" --variant "$1" --steps "${2:-$steps}" --seed 0 --threads 1 \
    --checkpoint-every 500 --world-pool "$pool" --feature-cache "$work/cache" ${extra[@]+"${extra[@]}"} >> "$work/$1.log" 2>&1
}
# One lane, or two (one core each). The state-only reference sees no image, so more steps cannot give it vision:
# it trains 2000 steps (its loss has flattened by then); every variant trains $steps.
if [ "${LANES:-1}" = 1 ]; then
  train full && train no_future && train no_vision && train no_future_no_vision && train no_world && train state_only 2000
else
  train full  # writes the cache entries the other runs map
  (train no_future_no_vision && train state_only 2000) &
  (train no_future && train no_vision && train no_world) &
  wait
fi
# Ship what extraction needs (not the optimizer state under resume/).
dest="$here/../copper_probe/assets/variants"
for v in full no_future no_vision no_future_no_vision no_world state_only; do
  mkdir -p "$dest/$v"
  cp "$work/$v"/{config.json,model.safetensors,text_embeddings.safetensors,training.json} "$dest/$v/"
done
# The closed-loop study evaluates the shipped variants by name, so it runs after the copy.
python "$here/closed_loop_study.py" "$work/study" --rollouts 10 --replicate-seed 1 --train-ds "$work/train_ds" \
  --feature-cache "$work/cache" --train-lanes "${LANES:-1}"
speeds="the runs trained one at a time (LANES=1)"
[ "${LANES:-1}" = 1 ] || speeds="the runs trained two at a time (LANES=2), one core each"
python "$here/variants_build_md.py" "$work" --speeds "$speeds"
