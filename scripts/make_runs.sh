#!/usr/bin/env bash
# The trained runs that benchmarks/RESULTS.md's tables name, rebuilt on the data of scripts/make_data.sh.
#     bash scripts/make_runs.sh DATA OUT [RUN ...]      # default: every run below; e.g. ... DATA OUT runC0if
# DATA is make_data.sh's folder (built here where missing: DATA/train, DATA/heldout). runC0i trains on
# DATA/inattentive/train: the same 14 worlds with a quarter of their people inattentive (TRAIN_INATTENTIVE=0.25),
# also built here; its held-out logs are DATA/heldout's. Runs go to OUT/RUN; a run whose last checkpoint exists
# is skipped. Every run stops at the step count of the run in benchmarks/journal/ (--max-steps), so the steps
# do not depend on the machine; --max-minutes is only a cap. On a 2-core CPU a run takes 35-70 min (all 12: ~11 h).
# --config takes a configs/*.json file: the preset it names, with the fields it lists changed.
# The data are rebuilt with today's annotation: runE0 to runR0 trained on the labels of 2026-12-17/18, before the
# kiss-icp timing fix of 2026-12-20, so their rebuilds will not repeat those runs' figures digit for digit.
set -euo pipefail
data=${1:?usage: make_runs.sh DATA OUT [RUN ...]}
out=${2:?usage: make_runs.sh DATA OUT [RUN ...]}
shift 2
wanted=("$@")
here=$(cd "$(dirname "$0")/.." && pwd)
sogm=${SOGM:-$here/.venv/bin/sogm}
export SOGM=$sogm
cfg=$here/configs
# `small` blends the tracker's forecast in since 2026-12-25 (net2d.tracker_prior); the runs measured before that
# are rebuilt with the recipe of their day: no_tracker_prior.json, or these settings after their config file
before_prior=(--set grid.track_velocity=false --set net2d.tracker_prior=false)

want() {  # RUN: is it asked for (no RUN given: every run)
    [ ${#wanted[@]} -eq 0 ] && return 0
    local w
    for w in "${wanted[@]}"; do [ "$w" = "$1" ] && return 0; done
    return 1
}
done_run() {  # RUN: already trained
    if [ -e "$out/$1/checkpoints/last.pt" ]; then echo "$out/$1 exists, skipped"; return 0; fi
    return 1
}

bash "$here/scripts/make_data.sh" "$data"
train=("$data"/train/logA2 "$data"/train/logB2 "$data"/train/logG{0..11})
mkdir -p "$out"

# Forecast: the shipped recipe, two seeds (2026-12-20)
if want runC0 && ! done_run runC0; then
    "$sogm" train "${train[@]}" --config "$cfg/no_tracker_prior.json" --out "$out/runC0" \
        --max-steps 2097 --max-minutes 85 --seed 0 --val-sessions s03_run --workers 1 --processes 2 --no-progress
fi
if want runC1 && ! done_run runC1; then
    "$sogm" train "${train[@]}" --config "$cfg/no_tracker_prior.json" --out "$out/runC1" \
        --max-steps 2097 --max-minutes 85 --seed 1 --val-sessions s03_run --workers 1 --processes 2 --no-progress
fi

# Forecast: today's `small` (the tracker's forecast blended in), the main job's 15 minutes of training (2026-12-25)
if want runP0 && ! done_run runP0; then
    "$sogm" train "${train[@]}" --preset small --out "$out/runP0" \
        --max-steps 1137 --max-minutes 60 --seed 0 --val-sessions s03_run --workers 1 --processes 2 --no-progress
fi
# the same training, best.pt and calibration chosen on simulator truth (what choosing without truth costs)
if want runP0gt && ! done_run runP0gt; then
    "$sogm" train "${train[@]}" --preset small --out "$out/runP0gt" --val-target gt \
        --max-steps 1137 --max-minutes 60 --seed 0 --val-sessions s03_run --workers 1 --processes 2 --no-progress
    "$sogm" calibrate "$out/runP0gt" --target gt
fi
# the same recipe on the training worlds with crowds that follow their buildings' routines (runI0), for the test
# buildings with intent crowds; selected on its own logA2's s03_run, as runP0
if want runI0 && ! done_run runI0; then
    mkdir -p "$data/intent"
    for split in heldout test test_intent lifelong; do
        [ -e "$data/intent/$split" ] || ln -s "../$split" "$data/intent/$split"
    done
    TRAIN_BEHAVIOUR=intent bash "$here/scripts/make_data.sh" "$data/intent"
    "$sogm" train "$data"/intent/train/logA2 "$data"/intent/train/logB2 "$data"/intent/train/logG{0..11} \
        --preset small --out "$out/runI0" --max-steps 1137 --max-minutes 60 --seed 0 --val-sessions s03_run \
        --workers 1 --processes 2 --no-progress
fi
# a robot that keeps learning its building: runP0 trained on, from its own weights, the past sessions of the 4 test
# buildings (DATA/lifelong, s00_map to s04_run) for 1000 (runL0) or 2000 steps (runL1: runL0 continued, as training
# is deterministic for a seed and a step count), chosen on their s05_run; s06_run and s07_run are kept to report
for run_steps in runL0:1000 runL1:2000; do
    name=${run_steps%:*}
    if want "$name" && ! done_run "$name"; then
        [ -e "$out/runP0/checkpoints/best.pt" ] || { echo "$name starts from runP0: train it first" >&2; exit 2; }
        "$sogm" train "$data"/lifelong/logL{0..3} --init "$out/runP0" --out "$out/$name" --max-steps "${run_steps#*:}" \
            --max-minutes 90 --seed 0 --val-sessions s05_run --test-sessions s06_run,s07_run --workers 1 \
            --processes 2 --no-progress
    fi
done

# Navigation: the same recipe on training worlds with inattentive people (runC0i), calibrated at a precision
# floor of 0.1 (runC0if, what every DeepSOGM / DeepLinSOGM / DeepFlowSOGM row reads; 2026-12-22 to 2026-12-24)
if want runC0i || want runC0if; then
    mkdir -p "$data/inattentive"
    for split in heldout test test_intent lifelong; do  # the same worlds as DATA's: not rebuilt
        [ -e "$data/inattentive/$split" ] || ln -s "../$split" "$data/inattentive/$split"
    done
    TRAIN_INATTENTIVE=0.25 bash "$here/scripts/make_data.sh" "$data/inattentive"
    itrain=("$data"/inattentive/train/logA2 "$data"/inattentive/train/logB2 "$data"/inattentive/train/logG{0..11})
    if ! done_run runC0i; then
        "$sogm" train "${itrain[@]}" --config "$cfg/no_tracker_prior.json" --out "$out/runC0i" \
            --max-steps 2097 --max-minutes 85 --seed 0 --val-sessions s03_run --workers 1 --processes 2 --no-progress
    fi
    if want runC0if && [ ! -e "$out/runC0if/calibration.json" ]; then
        rm -rf "$out/runC0if"
        cp -r "$out/runC0i" "$out/runC0if"
        "$sogm" calibrate "$out/runC0if" --min-precision 0.1
    fi
fi

# Forecast, options that ship off by default (2026-12-17 and 2026-12-18), each beside its same-seed small run.
# The journal's runE0, runH0, runV0 and runR0 stopped at 55 min; the steps below are where they stopped.
if want runE0 && ! done_run runE0; then
    "$sogm" train "${train[@]}" --config "$cfg/no_tracker_prior.json" --out "$out/runE0" \
        --max-steps 2028 --max-minutes 120 --seed 0 --val-sessions s03_run --workers 1 --processes 2 --no-progress
fi
if want runE1 && ! done_run runE1; then
    "$sogm" train "${train[@]}" --config "$cfg/no_tracker_prior.json" --out "$out/runE1" \
        --max-steps 2149 --max-minutes 120 --seed 1 --val-sessions s03_run --workers 1 --processes 2 --no-progress
fi
if want runK0 && ! done_run runK0; then
    "$sogm" train "${train[@]}" --config "$cfg/track_velocity.json" --out "$out/runK0" \
        --max-steps 2028 --max-minutes 120 --seed 0 --val-sessions s03_run --workers 1 --processes 2 --no-progress
fi
if want runK1 && ! done_run runK1; then
    "$sogm" train "${train[@]}" --config "$cfg/track_velocity.json" --out "$out/runK1" \
        --max-steps 2140 --max-minutes 120 --seed 1 --val-sessions s03_run --workers 1 --processes 2 --no-progress
fi
if want runKD0 && ! done_run runKD0; then
    "$sogm" train "${train[@]}" --config "$cfg/track_dropout.json" --out "$out/runKD0" \
        --max-steps 2028 --max-minutes 120 --seed 0 --val-sessions s03_run --workers 1 --processes 2 --no-progress
fi
if want runH0 && ! done_run runH0; then
    "$sogm" train "${train[@]}" --config "$cfg/history.json" --out "$out/runH0" "${before_prior[@]}" \
        --max-steps 2510 --max-minutes 120 --seed 0 --val-sessions s03_run --workers 1 --processes 2 --no-progress
fi
if want runH1 && ! done_run runH1; then
    "$sogm" train "${train[@]}" --config "$cfg/history.json" --out "$out/runH1" "${before_prior[@]}" \
        --max-steps 2140 --max-minutes 120 --seed 1 --val-sessions s03_run --workers 1 --processes 2 --no-progress
fi
if want runV0 && ! done_run runV0; then
    "$sogm" train "${train[@]}" --config "$cfg/five_frames.json" --out "$out/runV0" "${before_prior[@]}" \
        --max-steps 2209 --max-minutes 120 --seed 0 --val-sessions s03_run --workers 1 --processes 2 --no-progress
fi
if want runR0 && ! done_run runR0; then
    "$sogm" train "${train[@]}" --config "$cfg/flow_refine.json" --out "$out/runR0" "${before_prior[@]}" \
        --max-steps 2403 --max-minutes 120 --seed 0 --val-sessions s03_run --workers 1 --processes 2 --no-progress
fi
echo "runs in $out"
