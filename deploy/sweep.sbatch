#!/bin/bash
# A sweep planned with `trainer sweep plan --out $SWEEP_OUT ...` as a Slurm
# job array: task K does the runs K*CHUNK .. (K+1)*CHUNK of the plan, so an
# array of ceil(runs / CHUNK) tasks covers it within Slurm's MaxArraySize.
# Runs are idempotent (a finished one is skipped, a partial one resumed),
# so a failed or preempted task is just submitted again.
#
#   RUNS=$(wc -l < "$SWEEP_OUT/plan.jsonl")
#   sbatch --array=0-$(( (RUNS + CHUNK - 1) / CHUNK - 1 )) \
#          --export=ALL,SWEEP_OUT=$SWEEP_OUT,CHUNK=$CHUNK deploy/sweep.sbatch
#   # when every task is done:
#   trainer sweep collect --out "$SWEEP_OUT"
#
# SWEEP_OUT and the datasets named in the plan must be on a filesystem that
# every node sees (the runs lock `DATASET.lock` and `RUN_DIR.lock` beside
# them); EMBED_SERVER, if set, replaces the plan's embed-server URL.
#SBATCH --job-name=promptlam-sweep
#SBATCH --gres=gpu:1
#SBATCH --cpus-per-task=8
#SBATCH --time=04:00:00
#SBATCH --requeue
set -euo pipefail
: "${SWEEP_OUT:?set SWEEP_OUT to the folder given to trainer sweep plan --out}"
CHUNK=${CHUNK:-1}
TRAINER=${TRAINER:-trainer}
RUNS=$(wc -l < "$SWEEP_OUT/plan.jsonl")
START=$(( SLURM_ARRAY_TASK_ID * CHUNK ))
END=$(( START + CHUNK < RUNS ? START + CHUNK : RUNS ))
if (( START >= RUNS )); then
    echo "array task $SLURM_ARRAY_TASK_ID is past the plan's $RUNS runs"
    exit 0
fi
SERVER_ARGS=()
if [[ -n "${EMBED_SERVER:-}" ]]; then
    SERVER_ARGS=(--server "$EMBED_SERVER")
fi
exec "$TRAINER" sweep run --out "$SWEEP_OUT" --index "$START..$END" \
    --device "${DEVICE:-auto}" "${SERVER_ARGS[@]}"
