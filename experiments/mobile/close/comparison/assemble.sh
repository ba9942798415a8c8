#!/bin/bash
# Box Closing comparison: append the per-episode records of the runs evaluated in the session of 2026-12-24 to
# the committed records.jsonl (which already holds equibot_s0, dp_s0 and the first dp_s1 from 2026-12-22), then
# recompute results.* from the records alone. W is the work folder of run_info.json's commands.
#
#   bash experiments/mobile/close/comparison/assemble.sh runs/exp_close_v3
set -euo pipefail
W=${1:?usage: assemble.sh WORK_FOLDER}
HERE=experiments/mobile/close/comparison
TMP=$(mktemp -d)
equibot report --runs "$W/equibot_s1" --setups original R S P RSP --out "$TMP/eq" --save-records "$TMP/equibot_s1.jsonl"
# DP seed 1 retrained on 2026-12-24 (not the same model as 2026-12-22's dp_s1, see run_info.json): its R+S+P
# episodes only, as dp_s1b
equibot report --runs "$W/dp_s1b" --setups RSP --out "$TMP/dp" --save-records "$TMP/dp_s1b.jsonl"
equibot report --runs "$W/dp_aug_s0" "$W/dp_aug_s1" --setups original R S P RSP --out "$TMP/dpaug" --save-records "$TMP/dp_aug.jsonl"
cat "$TMP/equibot_s1.jsonl" "$TMP/dp_s1b.jsonl" "$TMP/dp_aug.jsonl" >> "$HERE/records.jsonl"
equibot report --records "$HERE/records.jsonl" --out "$HERE" \
    --title "Box Closing: EquiBot, DP, DP+Aug, 30 demos, 10,000 steps, 256 points, 20 test episodes per seed, 2 seeds"
