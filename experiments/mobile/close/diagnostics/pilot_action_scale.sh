#!/bin/bash
# Box Closing pilot (validation seeds only): EquiBot with its joint action scale from the largest action norm
# ("max", the task's setting until 2026-12-22) against the mean norm ("mean", which puts the pushing
# velocities near 1 in the canonical frame instead of near 0.1). Both runs side by side, one thread each;
# resumable (rerun the same command). The mean run is clipped at the data's largest action, the radius
# largest / mean action norm, printed to 4 decimals into WORK/clip_range_mean.txt (clipping it at 1 would
# cap most of its moving frames and slow it down, the very defect under test); the max run at 1.
# Further arguments go to both trainings (e.g. --set num_points=256, the cheaper cloud); STEPS (default
# 2500) sets the training length, and a larger STEPS continues finished runs from where they stopped.
# The general script, for any mobile task: experiments/mobile/diagnostics/pilot_action_scale.sh (which,
# by default, takes the same radius unrounded from the data: clip_sample_range_from_data).
#
#   bash experiments/mobile/close/diagnostics/pilot_action_scale.sh WORK [TRAIN_OPTION ...]   # WORK: demos and runs
#   STEPS=10000 bash experiments/mobile/close/diagnostics/pilot_action_scale.sh WORK --set num_points=256
set -euo pipefail
W=${1:?usage: pilot_action_scale.sh WORK_FOLDER [TRAIN_OPTION ...]}
mkdir -p "$W"
equibot demos --task close --num 30 --workers 2 --out "$W/close_demos.zarr"
RATIO=$(python - "$W/close_demos.zarr" <<'PY'
import sys
from equibot.data.normalize import fit_equibot
from equibot.data.store import EpisodeStore
with EpisodeStore.open(sys.argv[1]) as s:
    d = s.load(["pc", "state", "action"])
    print(f"{fit_equibot(d['pc'], d['state'], d['action'], s.state_layout, s.action_layout, 'mean')['max_action_norm']:.4f}")
PY
)
echo "mean run: clip_sample_range=$RATIO" | tee "$W/clip_range_mean.txt"
TASK=close STEPS=${STEPS:-2500} DEMOS=30 MEAN_CLIP=$RATIO \
    exec bash "$(dirname "$0")/../../diagnostics/pilot_action_scale.sh" "$@"
