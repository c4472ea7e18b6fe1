#!/usr/bin/env bash
# Device calls of experiments/protocol.py: train (or resume) one or more runs, one after another,
# each for at most PROTOCOL_MINUTES of training, evaluate each once finished (an evaluation the stage's
# limit cut off resumes at its first test set not saved), and bring back one archive per run.
# Run from the repo root with the wheels in .whl and the real BARN maps in .barn
# (cp ../shared/data/barn/barn_train.npz .barn/; both git-ignored, both carried):
#   bash benchmarks/protocol_call.sh nav/barn250/student/clutr [nav/barn50/student/base ...]
#   PROTOCOL_SEEDS=2 bash benchmarks/protocol_call.sh nav/barn250/student/gacl/1   # 2 further seeds, base seed 1
# A fifth field K > 0 runs further seeds of a run under base seed K (protocol.py's --base-seed; its
# folder is METHOD-base-seed-K, which `protocol.py tables` pools with METHOD's seeds; no kept students).
# PROTOCOL_SET="FIELD=VALUE ..." with PROTOCOL_TAG=NAME makes each an investigation run (protocol.py's
# --set/--tag: folder METHOD[-base-seed-K]-NAME, left out of tables and plan; no kept students), e.g.
#   PROTOCOL_SET=student.target_kl=0.05 PROTOCOL_TAG=kl005 bash benchmarks/protocol_call.sh nav/barn250/student/gacl/1
# PROTOCOL_MINUTES (default 6.5) bounds each run's training; PROTOCOL_SEEDS overrides the seeds;
# PROTOCOL_SMOKE=1 runs the tiny preset (a check of the call on a CPU, no result).
# What comes back in $OUT, per run: <env>_<reference>_<budget>_<method>.log and .tar.gz; unpack
# the archive in the repo root (tar xzf NAME.tar.gz): a finished run's config.json, metrics.csv.gz
# (`protocol.py archive-metrics`: gzip, 5 significant digits),
# evaluation.json and log go to benchmarks/data/protocol/<run>/ and, for Tables I-II (protocol.py keeps_students), its kept
# students to benchmarks/data/policies/<env>-<reference>-<budget>-<method>/; an unfinished run comes back
# whole under runs/protocol/<run>/ (its checkpoint), to carry into the next call, which resumes it;
# one whose checkpoint is over 15 MiB (the quadruped's with an antagonist) comes back without it,
# and resumes only on the same warm machine (runs/ stays there between calls).
set -u
. benchmarks/device_prelude.sh || exit 1
for run in "$@"; do
  IFS=/ read -r env reference budget method base_seed <<< "$run"
  base_seed=${base_seed:-0}
  run_name=$method; [ "$base_seed" != 0 ] && run_name=$method-base-seed-$base_seed
  sets=(); for item in ${PROTOCOL_SET:-}; do sets+=(--set "$item"); done
  [ -n "${PROTOCOL_TAG:-}" ] && run_name=$run_name-$PROTOCOL_TAG && sets+=(--tag "$PROTOCOL_TAG")
  name=${env}_${reference}_${budget}_${run_name}
  folder=runs/protocol/$env/$reference/$budget/$run_name
  stage $name 560 python3 experiments/protocol.py --results runs/protocol run --env $env --reference $reference \
    --budget $budget --method $method --base-seed $base_seed --maps .barn/barn_train.npz \
    --time-limit ${PROTOCOL_MINUTES:-6.5} ${PROTOCOL_SEEDS:+--seeds $PROTOCOL_SEEDS} ${PROTOCOL_SMOKE:+--smoke} ${sets[@]+"${sets[@]}"}
  [ -d $folder ] && cat "$OUT/$name.log" >> $folder/calls.log  # every call's log of the run, resumed ones too
  if [ -f $folder/evaluation.json ]; then
    data=benchmarks/data/protocol/$env/$reference/$budget/$run_name
    mkdir -p $data
    cp $folder/config.json $folder/evaluation.json $data/ && python3 experiments/protocol.py archive-metrics $folder/metrics.csv $data/metrics.csv.gz
    cp $folder/calls.log $data/train.log
    kept=()
    if [ -d $folder/kept ]; then  # protocol.py keeps_students: Tables I and II at equal student steps
      policies=benchmarks/data/policies/$env-$reference-$budget-$method
      mkdir -p $policies && cp $folder/kept/config.json $folder/kept/policy.npz $policies/ && kept=($policies)
    fi
    tar czf "$OUT/$name.tar.gz" $data "${kept[@]}"
  elif [ -d $folder ]; then
    tar czf "$OUT/$name.tar.gz" $folder
    if [ "$(stat -c %s "$OUT/$name.tar.gz")" -gt $((15 * 1024 * 1024)) ]; then  # over what a call brings back
      echo "=== $name: unfinished, and its checkpoint is too large to come back: run the same command again on" \
        "this warm machine to resume it; what comes back is its progress (config, metrics, logs)"
      tar czf "$OUT/$name.tar.gz" --exclude=checkpoints --exclude=snapshots --exclude=policy --exclude=tensorboard $folder
    fi
  fi
done
ls -la "$OUT"
