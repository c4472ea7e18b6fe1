#!/usr/bin/env bash
# Investigations on the device machine, kept to reproduce the figures of benchmarks/RESULTS.md
# that came from them (issue 7's 128-env loop: baselines at old commits checked out beside HEAD,
# variants as patches, the loop census, the cost split, profiles); what a user runs is in
# benchmarks/gpu_bench.sh. Run from the repo root with the wheels in .whl, by named stage:
#   bash benchmarks/investigations/gpu_investigations.sh cmdbuf128 loops128     # 3-5 minutes each
# Stages: base128 gacl128 env128 cmdbuf128 loops_base128 loops128 seeds128 cost_nav128 profile_nav128 cost_nav.
set -u
. benchmarks/device_prelude.sh || exit 1
# A baseline commit checked out beside HEAD, printed as the prefix that runs a command there
# (`stage` runs its command through `timeout`, which cannot run a shell function).
at_commit() {
  [ -d /tmp/at_$1 ] || git worktree add -f /tmp/at_$1 $1 > /dev/null 2>&1 || { echo false; return 1; }  # a stage that fails
  echo env -C /tmp/at_$1 PYTHONPATH=/tmp/site:/tmp/at_$1/src JAX_COMPILATION_CACHE_DIR=/tmp/at_$1/.jaxcache
}
# The working tree with benchmarks/investigations/patches/NAME.patch applied, in /tmp/with_NAME, printed as a prefix
# like at_commit's: a variant measured beside HEAD without a commit of its own.
with_patch() {
  local root=$PWD dir=/tmp/with_$1
  if [ ! -d $dir ]; then
    mkdir -p $dir && cp -r src benchmarks experiments pyproject.toml $dir/ \
      && git -C $dir apply "$root/benchmarks/investigations/patches/$1.patch" || { rm -rf $dir; echo false; return 1; }
  fi
  echo env -C $dir PYTHONPATH=/tmp/site:$dir/src JAX_COMPILATION_CACHE_DIR=$dir/.jaxcache
}
T128="python3 benchmarks/train_throughput.py --env nav --envs 128 --outer-steps 5 --repeats 2"
E128="python3 benchmarks/env_throughput.py --env nav --batch 128 4096 16384 --steps 20"
run_stage() {
  case $1 in
    # issue 7: the latency-bound 128-env loop at HEAD beside the commits before each change made
    # for it (608f219: before the zero-row solver skip; 6bd6058: before the side-by-side agents;
    # 68aad14: before the LiDAR's fixed-length head), each pair in one call on one card
    base128) stage base128_head 90 $T128 --methods base --json "$OUT/base128_head.json"
        stage base128_608f219 90 $(at_commit 608f219) $T128 --methods base --json "$OUT/base128_608f219.json" ;;
    gacl128) stage gacl128_head 150 $T128 --methods gacl --json "$OUT/gacl128_head.json"
        stage gacl128_6bd6058 150 $(at_commit 6bd6058) $T128 --methods gacl --json "$OUT/gacl128_6bd6058.json" ;;
    env128) stage env128_head 100 $E128 --json "$OUT/env128_head.json"
        stage env128_608f219 100 $(at_commit 608f219) $E128 --json "$OUT/env128_608f219.json"
        stage env128_68aad14 100 $(at_commit 68aad14) $E128 --json "$OUT/env128_68aad14.json" ;;
    # the same Base RL and GACL loops with whole loops as CUDA graphs, beside XLA's default (which
    # captures straight-line fusions, library calls and conditionals, but runs each `while`
    # iteration from the host, copying its predicate): +WHILE adds loops to the defaults (a
    # conditional node keeps a loop on the device), and unroll_loops lays out known-count loops
    cmdbuf128) for m in base gacl; do stage cmdbuf128_${m}_default 150 $T128 --methods $m --json "$OUT/cmdbuf128_${m}_default.json"
        XLA_FLAGS=--xla_gpu_enable_command_buffer=+WHILE \
          stage cmdbuf128_${m}_while 150 $T128 --methods $m --json "$OUT/cmdbuf128_${m}_while.json"
        XLA_FLAGS="--xla_gpu_enable_command_buffer=+WHILE --xla_gpu_command_buffer_unroll_loops=true" \
          stage cmdbuf128_${m}_unrolled 150 $T128 --methods $m --json "$OUT/cmdbuf128_${m}_unrolled.json"; done ;;
    # Base RL alone, the two ways of taking the loops off the host side by side: XLA's +WHILE
    # command buffers, and the nav step's own known-count loops unrolled (patches/nav_unrolled.patch:
    # the substep scan; the env's LiDAR scan has no fixed-length loop since issue 28)
    loops_base128) stage loops_base128_default 150 $T128 --methods base --json "$OUT/loops_base128_default.json"
        XLA_FLAGS=--xla_gpu_enable_command_buffer=+WHILE \
          stage loops_base128_while 150 $T128 --methods base --json "$OUT/loops_base128_while.json"
        stage loops_base128_patched 150 $(with_patch nav_unrolled) $T128 --methods base --json "$OUT/loops_base128_patched.json"
        XLA_FLAGS=--xla_gpu_enable_command_buffer=+WHILE \
          stage loops_base128_patched_while 150 $(with_patch nav_unrolled) $T128 --methods base --json "$OUT/loops_base128_patched_while.json" ;;
    # the loops one env step runs on the GPU after XLA's own unrolling (loop_census.py)
    loops128) for m in base gacl; do stage loops128_$m 120 python3 benchmarks/investigations/loop_census.py --env nav --method $m \
        --preset paper --envs 128 --rollout-steps 7 --json "$OUT/loops128_$m.json"; done ;;
    # issue 7's five seeds in one program, beside one seed
    seeds128) stage seeds128_1 150 $T128 --methods gacl --json "$OUT/seeds128_1.json"
        stage seeds128_5 200 $T128 --methods gacl --seeds 5 --json "$OUT/seeds128_5.json" ;;
    cost_nav128) stage cost_nav128 280 python3 benchmarks/investigations/cost_split.py --env nav --envs 128 --repeats 2 \
        --trace /tmp/cost_traces --json "$OUT/cost_nav128.json" ;;
    profile_nav128) stage profile_nav128 200 python3 benchmarks/train_throughput.py --env nav --methods base gacl --envs 128 --outer-steps 1 --repeats 1 \
        --trace /tmp/traces --json "$OUT/profile_nav128.json" ;;  # traces stay on the machine (too big to come back)
    cost_nav) stage cost_nav 150 python3 benchmarks/investigations/cost_split.py --env nav --envs 1024 --repeats 2 --json "$OUT/cost_nav.json" ;;
    *) echo "unknown stage $1 (base128 gacl128 env128 cmdbuf128 loops_base128 loops128 seeds128 cost_nav128 profile_nav128 cost_nav)"; return 2 ;;
  esac
}
[ $# -gt 0 ] || { echo "name one or more stages: base128 gacl128 env128 cmdbuf128 loops_base128 loops128 seeds128 cost_nav128 profile_nav128 cost_nav"; exit 2; }
for s in "$@"; do run_stage "$s"; done
echo done
