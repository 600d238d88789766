#!/usr/bin/env bash
# `make demo`: trains a small Metric-Solver (configs/demo.py) on procedural
# synthetic scenes, evaluates it on held-out indoor and outdoor scenes and
# writes runs/demo/: the checkpoint, results.json and pictures. About 10-15
# minutes on 2 CPU cores. A finished run is kept: a second `make demo` only
# evaluates again (delete runs/demo to start over).
#
#   bash demo.sh                 # what `make demo` runs, after setting up .venv
#   WORKDIR=/tmp/d bash demo.sh  # another run directory
set -euo pipefail
cd "$(dirname "$0")"
PYTHON=${PYTHON:-.venv/bin/python}
WORKDIR=${WORKDIR:-runs/demo}
CONFIG=configs/demo.py
export HF_HUB_OFFLINE=1

start=$(date +%s)
echo "== msjax demo: training $CONFIG on synthetic scenes -> $WORKDIR (losses: $WORKDIR/metrics.jsonl)"
# --verbosity=-1: warnings and errors only, so that the progress bar stays readable.
"$PYTHON" train.py --config "$CONFIG" --workdir "$WORKDIR" --verbosity=-1
trained=$(date +%s)
echo "== training took $(( (trained - start) / 60 )) min $(( (trained - start) % 60 )) s; evaluating on held-out scenes"
status=0
"$PYTHON" -m msjax.demo --config "$CONFIG" --workdir "$WORKDIR" || status=$?
end=$(date +%s)
# CPU time of all the demo's processes (user, system): on a busy machine, half
# their sum is about the wall time the demo would take on 2 free cores.
# `times` in this shell, not in a pipeline's subshell (which has no children).
times_file=$(mktemp)
times > "$times_file"
cpu=$(tail -n 1 "$times_file")
rm -f "$times_file"
echo "== msjax demo: $(( (end - start) / 60 )) min $(( (end - start) % 60 )) s in all (CPU user, system: $cpu);" \
  "checkpoint: $WORKDIR/checkpoints"
exit $status
