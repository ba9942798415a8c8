#!/bin/bash
# A validation pilot of EquiBot's joint action scale on one mobile task: the largest action norm ("max")
# against the mean norm ("mean"), each clipped at the data's largest action (clip_sample_range_from_data:
# the unit ball under "max", a ball of radius largest / mean norm under "mean"). Both trainings side by
# side, one thread each, then 10 validation episodes each (seeds 200000-200009) and the open-loop action
# magnitudes by phase; resumable (rerun the same command; a larger STEPS continues finished runs).
# MEAN_CLIP=R clips the mean run at the constant R instead (how the Box Closing pilot was run, with the
# radius printed to 4 decimals: close/diagnostics/pilot_action_scale.sh).
#
#   TASK=cover STEPS=10000 DEMOS=30 bash experiments/mobile/diagnostics/pilot_action_scale.sh WORK --set num_points=256
set -euo pipefail
W=${1:?usage: TASK=fold|cover|close pilot_action_scale.sh WORK_FOLDER [TRAIN_OPTION ...]}
shift
EXTRA=("$@")
TASK=${TASK:?set TASK=fold, cover or close}
STEPS=${STEPS:-10000}
DEMOS=${DEMOS:-30}
CKPT=step_$(printf %07d "$STEPS")
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
mkdir -p "$W"
equibot demos --task "$TASK" --num "$DEMOS" --workers 2 --out "$W/${TASK}_demos.zarr"
pilot() {
  local v=$1 run=$W/equibot_$1
  # "max": the unit ball is the data's largest action; both spelled out, whatever the task's settings
  local clip=(--set clip_sample_range_from_data=false --set clip_sample_range=1.0)
  if [ "$v" = mean ]; then
    if [ -n "${MEAN_CLIP:-}" ]; then clip=(--set clip_sample_range_from_data=false --set clip_sample_range="$MEAN_CLIP")
    else clip=(--set clip_sample_range_from_data=true --set clip_sample_range=1.0); fi
  fi
  local resume=()
  [ -f "$run/run.json" ] && resume=(--resume)   # continue a started run
  equibot train --task "$TASK" --method equibot --data "$W/${TASK}_demos.zarr" --run "$run" --seed 0 --steps "$STEPS" \
    --lr 1e-3 --state-every 500 --compile --set action_scale_stat="$v" "${clip[@]}" "${EXTRA[@]}" "${resume[@]}" \
    > "$W/train_$v.log" 2>&1
  grep -q "\"$CKPT\"" "$run/eval/original.json" 2>/dev/null || equibot eval --run "$run" --setups original --episodes 10 \
    --seed-start validation --checkpoints 1 --workers 1 --videos 1 > "$W/eval_$v.log" 2>&1
  python experiments/mobile/diagnostics/action_magnitude.py --store "$W/${TASK}_demos.zarr" \
    --policy "$run/checkpoints/$CKPT" --by-phase --out "$W/action_magnitude_$v.json" > "$W/magnitude_$v.log" 2>&1
}
pilot max & a=$!
pilot mean & b=$!
wait $a
wait $b   # a failed run stops the script with its status (its log is in WORK)
