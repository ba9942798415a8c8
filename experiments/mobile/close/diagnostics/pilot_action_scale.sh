#!/bin/bash
# Box Closing pilot (validation seeds only): EquiBot with its joint action scale from the largest action norm
# (the preset, "max") against the mean norm ("mean", which puts the pushing velocities near 1 in the canonical
# frame instead of near 0.1). Both runs side by side, one thread each; resumable (rerun the same command).
# Both clip the denoiser's predicted clean sample at the data's largest action: the preset's unit ball
# under "max", a ball of radius (largest norm / mean norm) under "mean" (clipping that run at 1 would cap
# most of its moving frames and slow it down, the very defect under test).
# Further arguments go to both trainings (e.g. --set num_points=256, the cheaper cloud); STEPS (default
# 2500) sets the training length, and a larger STEPS continues finished runs from where they stopped.
#
#   bash experiments/mobile/close/diagnostics/pilot_action_scale.sh WORK [TRAIN_OPTION ...]   # WORK: demos and runs
#   STEPS=10000 bash experiments/mobile/close/diagnostics/pilot_action_scale.sh WORK --set num_points=256
set -euo pipefail
W=${1:?usage: pilot_action_scale.sh WORK_FOLDER [TRAIN_OPTION ...]}
shift
EXTRA=("$@")
STEPS=${STEPS:-2500}
CKPT=step_$(printf %07d "$STEPS")
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
mkdir -p "$W"
equibot demos --task close --num 30 --workers 2 --out "$W/close_demos.zarr"
# the mean run's clip radius: largest over mean action norm in the canonical frame (= ratio of the two
# runs' target_norm, equibot.data.normalize.fit_equibot)
RATIO=$(python - "$W/close_demos.zarr" <<'PY'
import sys
from equibot.data.normalize import fit_equibot
from equibot.data.store import EpisodeStore
with EpisodeStore.open(sys.argv[1]) as s:
    d = s.load(["pc", "state", "action"])
    fit = {v: fit_equibot(d["pc"], d["state"], d["action"], s.state_layout, s.action_layout, v)["target_norm"]
           for v in ("max", "mean")}
print(f"{fit['mean'] / fit['max']:.4f}")
PY
)
echo "mean run: clip_sample_range=$RATIO" | tee "$W/clip_range_mean.txt"
pilot() {
  local v=$1 run=$W/equibot_$1
  local clip=1.0
  [ "$v" = mean ] && clip=$RATIO
  local resume=()
  [ -f "$run/run.json" ] && resume=(--resume)   # continue a started run
  equibot train --task close --method equibot --data "$W/close_demos.zarr" --run "$run" --seed 0 --steps "$STEPS" \
    --lr 1e-3 --state-every 500 --compile --set action_scale_stat="$v" --set clip_sample_range="$clip" "${EXTRA[@]}" "${resume[@]}" > "$W/train_$v.log" 2>&1
  grep -q "\"$CKPT\"" "$run/eval/original.json" 2>/dev/null || equibot eval --run "$run" --setups original --episodes 10 \
    --seed-start validation --checkpoints 1 --workers 1 --videos 1 > "$W/eval_$v.log" 2>&1
  python experiments/mobile/diagnostics/action_magnitude.py --store "$W/close_demos.zarr" \
    --policy "$run/checkpoints/$CKPT" --by-phase --out "$W/action_magnitude_$v.json" > "$W/magnitude_$v.log" 2>&1
}
pilot max & a=$!
pilot mean & b=$!
wait $a
wait $b   # a failed run stops the script with its status (its log is in WORK)
