#!/bin/bash
# Box Closing comparison: the committed records.jsonl of 2026-12-22 (equibot_s0, dp_s0 and a first dp_s1) joined by
# the runs evaluated on 2026-12-24, then results.* recomputed from the records alone. W is the work folder of
# run_info.json's commands.
#
#   bash experiments/mobile/close/comparison/assemble.sh runs/exp_close_v3
#
# The first dp_s1 lost its run (with the work folder) before its R+S+P episodes; it was retrained with the same
# command as dp_s1b, which is another model (training does not reproduce across CPU kinds), evaluated on every
# setup, and takes its place: its records are dropped here (they stay in git history, commit 3b05dce).
set -euo pipefail
W=${1:?usage: assemble.sh WORK_FOLDER}
HERE=experiments/mobile/close/comparison
TMP=$(mktemp -d)
equibot report --runs "$W/equibot_s1" --setups original R S P RSP --out "$TMP/eq" --save-records "$TMP/equibot_s1.jsonl"
equibot report --runs "$W/dp_s1b" --setups original R S P RSP --out "$TMP/dp" --save-records "$TMP/dp_s1b.jsonl"
equibot report --runs "$W/dp_aug_s0" "$W/dp_aug_s1" --setups original R S P RSP --out "$TMP/dpaug" --save-records "$TMP/dp_aug.jsonl"
grep -v '"run":"dp_s1",' "$HERE/records.jsonl" > "$TMP/kept.jsonl"
# video paths relative to the checkout, as in the records committed before
cat "$TMP/kept.jsonl" "$TMP/equibot_s1.jsonl" "$TMP/dp_s1b.jsonl" "$TMP/dp_aug.jsonl" | sed "s#\"$PWD/#\"#g" > "$HERE/records.jsonl"
equibot report --records "$HERE/records.jsonl" --out "$HERE" \
    --title "Box Closing: EquiBot, DP, DP+Aug, 30 demos, 10,000 steps, 256 points, 2 training seeds, 20 test episodes per seed"
