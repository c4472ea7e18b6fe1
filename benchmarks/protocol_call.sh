#!/usr/bin/env bash
# One device call of experiments/protocol.py: train (or resume, on a warm machine) one run for at
# most ~7 minutes, evaluate it once finished, and bring back what the tables and the kept
# policies need. Run from the repo root with the wheels in .whl and the real BARN maps in .barn
# (cp ../shared/data/barn/barn_train.npz .barn/; both git-ignored, both carried):
#   bash benchmarks/protocol_call.sh nav barn250 student gacl
# PROTOCOL_MINUTES (default 6.5) bounds the training of the call; PROTOCOL_SEEDS overrides the seeds.
# What comes back in $OUT: <env>_<reference>_<budget>_<method>_{config.json,metrics.csv,evaluation.json,log}
# and, once finished, ..._kept_{config.json,policy.npz}; they belong under benchmarks/data/protocol/ (the run's
# folder there) and benchmarks/data/policies/<env>-<reference>-<budget>-<method>/ (the kept students).
set -u
. benchmarks/device_prelude.sh || exit 1
env=$1 reference=$2 budget=$3 method=$4
name=${env}_${reference}_${budget}_${method}
folder=runs/protocol/$env/$reference/$budget/$method
stage $name 540 python3 experiments/protocol.py --results runs/protocol run --env $env --reference $reference \
  --budget $budget --method $method --maps .barn/barn_train.npz --time-limit ${PROTOCOL_MINUTES:-6.5} \
  ${PROTOCOL_SEEDS:+--seeds $PROTOCOL_SEEDS}
for f in config.json metrics.csv evaluation.json; do [ -f $folder/$f ] && cp $folder/$f "$OUT/${name}_$f"; done
for f in config.json policy.npz; do [ -f $folder/kept/$f ] && cp $folder/kept/$f "$OUT/${name}_kept_$f"; done
ls -la "$OUT"
