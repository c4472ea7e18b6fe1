#!/usr/bin/env bash
# Issue 28's device call on one card: the LiDAR scan (lidar.scan) beside the brute-force reference
# (nav.lidar_scan=reference), each figure beside its baseline in the same call; then, in what is
# left of the call's budget, Base RL at 128 envs under XLA's defaults beside +WHILE command
# buffers, the paper's 128 envs with ten seeds in one program, scan == reference on the card,
# and our PPO beside brax's. Run from the repo root with the wheels in .whl (carried):
#   bash benchmarks/perf_call.sh              # under 8 minutes on one H100, first compiles included
#   bash benchmarks/perf_call.sh base128_seeds10 exact_on_card ppo_vs_brax   # only these stages
# Stages, in order: env_scan gacl_spans gacl_reference base128_default base128_while
# base128_seeds10 gacl128_seeds10 exact_on_card ppo_vs_brax (the budget rarely reaches the last ones
# in one call: name them in a second).
# PERF_BUDGET (seconds, default 465) bounds the call from its start; a stage that would not fit in
# what is left is skipped (said so in its log). PERF_SMALL=1 runs every stage at toy sizes (the
# script's CPU check). What comes back in $OUT: one .log per stage and its --json.
set -u
. benchmarks/device_prelude.sh || exit 1
budget=${PERF_BUDGET:-465}
if [ -n "${PERF_SMALL:-}" ]; then  # toy sizes: every stage's command line, in minutes on a CPU
  scan_envs=8 loop_envs=4 base_envs=4 env_steps=2 loop="--rollout-steps 4 --set vae.steps=2" base_steps=1
  brax="--outer-steps 2 --evals 2 --eval-tasks 4 --set num_envs=4 --set rollout_steps=4" card=cpu scale=8
else
  scan_envs=16384 loop_envs=4096 base_envs=128 env_steps=20 loop="--set vae.steps=1000" base_steps=5
  brax="--outer-steps 40 --evals 3" card=cuda scale=1
fi
# `stage` under the call's budget: at most LIMIT seconds (x scale) and what is left, skipped below MIN seconds
known=" env_scan gacl_spans gacl_reference base128_default base128_while base128_seeds10 gacl128_seeds10 exact_on_card ppo_vs_brax "
for name in "$@"; do
  [[ "$known" == *" $name "* ]] || { echo "error: unknown stage '$name'; the stages:$known"; exit 2; }
done
stages=" $* "
bounded() {
  local name=$1 limit=$(($2 * scale)) min=$3; shift 3
  [ "$stages" = "  " ] || [[ "$stages" == *" $name "* ]] || return 0
  local left=$((budget - SECONDS))
  if [ $left -lt $min ]; then echo "=== $name skipped: ${left} s left of the call's ${budget} s" | tee "$OUT/$name.log"; return; fi
  stage $name $((left < limit ? left : limit)) "$@"
}
nav_env="python3 benchmarks/env_throughput.py --env nav --batch $scan_envs --steps $env_steps"
gacl="python3 benchmarks/train_throughput.py --env nav --methods gacl --envs $loop_envs --outer-steps 1 --repeats 2 $loop"
base="python3 benchmarks/train_throughput.py --env nav --methods base --envs $base_envs --outer-steps $base_steps --repeats 2"
# 1. LiDAR scans/s and nav env steps/s at 16 k envs, the scan beside the reference (one process)
bounded env_scan 130 60 $nav_env --variant lidar_scan=spans --variant lidar_scan=reference --json "$OUT/env_scan.json"
# 2. the whole GACL loop at 4096 envs with either scan (the VAE's length does not enter the loop)
bounded gacl_spans 140 60 $gacl --json "$OUT/gacl_spans.json"
bounded gacl_reference 140 60 $gacl --set nav.lidar_scan=reference --json "$OUT/gacl_reference.json"
# 3. Base RL at the paper's 128 envs: XLA's defaults beside whole loops as CUDA graphs
bounded base128_default 70 50 $base --json "$OUT/base128_default.json"
XLA_FLAGS=--xla_gpu_enable_command_buffer=+WHILE \
  bounded base128_while 70 50 $base --json "$OUT/base128_while.json"
# 3b. the paper's 128 envs, ten seeds vmapped in one program (session 6's figures in RESULTS.md predate the new scan)
bounded base128_seeds10 90 50 $base --seeds 10 --json "$OUT/base128_seeds10.json"
bounded gacl128_seeds10 120 60 python3 benchmarks/train_throughput.py --env nav --methods gacl --envs $base_envs \
  --outer-steps $base_steps --repeats 2 --seeds 10 $loop --json "$OUT/gacl128_seeds10.json"
# 4. scan == scan_reference with the card's arithmetic (generated maps; the real ones too where shared/ holds them)
JAX_PLATFORMS=$card bounded exact_on_card 90 40 python3 -m pytest -q -p no:cacheprovider tests/test_lidar.py \
  -k "equals_the_reference or spans_hold or further_row_chunks"
# 5. our PPO beside brax's ppo.train (brax runs through envs.wrappers.brax_trainer_compat on jax >= 0.10)
bounded ppo_vs_brax 200 100 python3 benchmarks/ppo_vs_brax.py --env nav --preset paper $brax --json "$OUT/ppo_vs_brax.json"
echo "=== done after ${SECONDS} s"
ls -la "$OUT"
