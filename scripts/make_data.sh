#!/usr/bin/env bash
# The simulated data behind benchmarks/RESULTS.md, in three disjoint splits of worlds (seeds):
#   DIR/train/      14 worlds that runs train on;
#   DIR/heldout/    4 validation worlds (seeds 12-15): checkpoint selection, calibration and every recipe or
#                   default choice are made on these (they are also what the older tables report);
#   DIR/test/       4 test worlds (seeds 40-43), used only to report the tables, never to choose anything;
#   DIR/test_intent/ the same 4 buildings with crowds that follow their routines (--crowd-behaviour intent),
#                   likewise only reported.
#   DIR/lifelong/   the same 4 buildings again with intent crowds, 8 longer sessions each: a building's past
#                   (s00_map to s04_run) to learn it from, s05_run to choose on, s06_run and s07_run to report
#                   (what a robot that keeps learning its building would have; scripts/make_runs.sh runL0).
# Navigation episodes split the same way: seeds 0-203 (`sogm nav --seed 0`) for choices, and seeds from 10000
# (`sogm nav --seed 10000`) for the test tables only.
# ~50 min on 2 cores.
#     bash scripts/make_data.sh DIR      # DIR/train/log*, DIR/heldout/log{C2,D,E,F}, DIR/test/log{T0..T3}
# TRAIN_INATTENTIVE=F makes that fraction of the training worlds' people walk on without avoiding the robot
# (`sogm simulate --inattentive`, as in the navigation benchmark's crowds); the held-out worlds stay as they are.
# TRAIN_BEHAVIOUR=intent gives the training worlds' people their building's routines (`--crowd-behaviour`).
set -euo pipefail
dir=${1:?usage: make_data.sh DIR}
sogm=${SOGM:-$(dirname "$0")/../.venv/bin/sogm}
make_log() {  # out seed sessions frames crowd [gt]
    [ -e "$1/.done" ] && return
    rm -rf "$1"
    "$sogm" simulate --out "$1" --seed "$2" --sessions "$3" --frames "$4" --crowd "$5" --inattentive "$inattentive" \
        --crowd-behaviour "$behaviour" --quiet
    "$sogm" annotate "$1" --workers 2 --quiet
    "$sogm" sogm-labels "$1" >/dev/null
    [ "${6:-}" = gt ] && "$sogm" sogm-labels "$1" --source gt >/dev/null
    touch "$1/.done"
    echo "$1 done"
}
inattentive=${TRAIN_INATTENTIVE:-0}
behaviour=${TRAIN_BEHAVIOUR:-random}
make_log "$dir/train/logA2" 10 4 120 MEDIUM
make_log "$dir/train/logB2" 11 3 120 HIGH
crowds=(MEDIUM HIGH LOW HIGH MEDIUM HIGH MEDIUM HIGH LOW HIGH MEDIUM HIGH)
for i in $(seq 0 11); do
    make_log "$dir/train/logG$i" $((20 + i)) 3 120 "${crowds[$i]}"
done
# validation: worlds (seeds) never trained on; scored against simulator truth
inattentive=0
behaviour=random
make_log "$dir/heldout/logC2" 12 2 100 MEDIUM gt
make_log "$dir/heldout/logD" 13 3 100 HIGH gt
make_log "$dir/heldout/logE" 14 3 150 LOW gt
make_log "$dir/heldout/logF" 15 3 150 MEDIUM gt
# test: worlds nothing is chosen on, one per crowd level and a second MEDIUM; scored against simulator truth
make_log "$dir/test/logT0" 40 3 150 LOW gt
make_log "$dir/test/logT1" 41 3 150 MEDIUM gt
make_log "$dir/test/logT2" 42 3 150 HIGH gt
make_log "$dir/test/logT3" 43 3 150 MEDIUM gt
# test, crowds with intent: the same buildings, people following their routines
behaviour=intent
levels=(LOW MEDIUM HIGH MEDIUM)
for i in 0 1 2 3; do
    make_log "$dir/test_intent/logI$i" $((40 + i)) 3 150 "${levels[$i]}" gt
done
for i in 0 1 2 3; do
    make_log "$dir/lifelong/logL$i" $((40 + i)) 8 250 "${levels[$i]}" gt
done
