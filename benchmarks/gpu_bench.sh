#!/usr/bin/env bash
# The device-machine benchmarks as named stages, so that one call can run one or two of them
# (the device tool's calls are often refused or taken back: short calls lose less). Run from the
# repo root with the wheels in .whl (see benchmarks/RESULTS.md); results land in $OUT (or
# ./bench_out). Limits are from H100/H200 compile times (GACL at 1024 envs: ~60 s per program).
#   benchmarks/gpu_bench.sh env_nav train_nav             # about 6 minutes
#   benchmarks/gpu_bench.sh                               # every stage, about 25 minutes (several calls)
# ppo_vs_brax.py (about 5 minutes at --outer-steps 100) and curricula_nav (about 8) are their own calls;
# base128, gacl128, env128, cmdbuf128, loops_base128, loops128, seeds128 and cost_nav128 (issue 7's 128-env comparisons, 3-5 minutes each) are
# not in the default list either.
set -u
. benchmarks/device_prelude.sh || exit 1
# One curriculum run of the methods comparison at the paper's size (10 seeds, the same 1000 held-out
# maps for every method); it continues runs/NAME if a --time-limit stopped it in an earlier call.
curriculum_run() {
  local name=$1 method=$2 steps=$3
  if [ -f runs/$name/evaluation.json ]; then :
  elif [ -f runs/$name/config.json ]; then
    stage $name 560 python3 experiments/run.py --resume runs/$name --time-limit 7.5 --eval-tasks 1000
  else
    stage $name 560 python3 experiments/run.py --preset paper --env nav --method $method --chunk 5 --eval-tasks 1000 \
      --seeds 10 --set num_outer_steps=$steps --time-limit 7.5 --out runs/$name
  fi > /dev/null
  for f in config.json metrics.csv evaluation.json; do [ -f runs/$name/$f ] && cp runs/$name/$f "$OUT/${name}_$f"; done
}
# A baseline commit checked out beside HEAD, printed as the prefix that runs a command there
# (`stage` runs its command through `timeout`, which cannot run a shell function).
at_commit() {
  [ -d /tmp/at_$1 ] || git worktree add -f /tmp/at_$1 $1 > /dev/null 2>&1 || { echo false; return 1; }  # a stage that fails
  echo env -C /tmp/at_$1 PYTHONPATH=/tmp/site:/tmp/at_$1/src JAX_COMPILATION_CACHE_DIR=/tmp/at_$1/.jaxcache
}
# The working tree with benchmarks/patches/NAME.patch applied, in /tmp/with_NAME, printed as a prefix
# like at_commit's: a variant measured beside HEAD without a commit of its own.
with_patch() {
  local root=$PWD dir=/tmp/with_$1
  if [ ! -d $dir ]; then
    mkdir -p $dir && cp -r src benchmarks experiments pyproject.toml $dir/ \
      && git -C $dir apply "$root/benchmarks/patches/$1.patch" || { rm -rf $dir; echo false; return 1; }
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
    # the substep scan and the LiDAR head; 10 loop-body runs per env step down to 1 in the CPU's census)
    loops_base128) stage loops_base128_default 150 $T128 --methods base --json "$OUT/loops_base128_default.json"
        XLA_FLAGS=--xla_gpu_enable_command_buffer=+WHILE \
          stage loops_base128_while 150 $T128 --methods base --json "$OUT/loops_base128_while.json"
        stage loops_base128_patched 150 $(with_patch nav_unrolled) $T128 --methods base --json "$OUT/loops_base128_patched.json"
        XLA_FLAGS=--xla_gpu_enable_command_buffer=+WHILE \
          stage loops_base128_patched_while 150 $(with_patch nav_unrolled) $T128 --methods base --json "$OUT/loops_base128_patched_while.json" ;;
    # the loops one env step runs on the GPU after XLA's own unrolling (loop_census.py)
    loops128) for m in base gacl; do stage loops128_$m 120 python3 benchmarks/loop_census.py --env nav --method $m \
        --preset paper --envs 128 --rollout-steps 7 --json "$OUT/loops128_$m.json"; done ;;
    # issue 7's five seeds in one program, beside one seed
    seeds128) stage seeds128_1 150 $T128 --methods gacl --json "$OUT/seeds128_1.json"
        stage seeds128_5 200 $T128 --methods gacl --seeds 5 --json "$OUT/seeds128_5.json" ;;
    cost_nav128) stage cost_nav128 280 python3 benchmarks/cost_split.py --env nav --envs 128 --repeats 2 \
        --trace /tmp/cost_traces --json "$OUT/cost_nav128.json" ;;
    # issue 10: three runs share the card (each is latency-bound at 128 envs; their compiles overlap
    # on the host's cores), so their SPS lines are not speed figures; every run takes as many env steps
    # as session 6's Base RL (120 outer steps; gacl_plr also trains an antagonist, so 60)
    curricula_nav) (export XLA_PYTHON_CLIENT_PREALLOCATE=false
        curriculum_run plr10 plr 120 & curriculum_run accel10 accel 120 & curriculum_run gaclplr10 gacl_plr 60 & wait
        tail -n 3 "$OUT"/plr10.log "$OUT"/accel10.log "$OUT"/gaclplr10.log) ;;
    env_nav) stage env_nav 150 python3 benchmarks/env_throughput.py --env nav --batch 1024 4096 16384 32768 --steps 20 --json "$OUT/env_nav.json" ;;
    quad_variants) stage quad_variants 170 python3 benchmarks/env_throughput.py --env quadruped --batch 4096 --steps 20 \
        --variant contacts=full --variant contacts=feet --variant contacts=feet,solver_iterations=1,ls_iterations=5 --json "$OUT/quad_variants.json" ;;
    nav_variants) stage nav_variants 150 python3 benchmarks/env_throughput.py --env nav --batch 4096 16384 --steps 20 \
        --variant collision=mjx --variant collision=scene --json "$OUT/nav_variants.json" ;;
    env_quad) stage env_quad 150 python3 benchmarks/env_throughput.py --env quadruped --batch 1024 4096 16384 --steps 20 --brax-ant --json "$OUT/env_quad.json" ;;
    sharded_n1) stage sharded_n1 240 python3 benchmarks/train_throughput.py --env nav --methods gacl --envs 1024 --outer-steps 1 --repeats 3 --devices 1 --compare-plain --json "$OUT/sharded_n1.json" ;;
    train_nav) stage train_nav 330 python3 benchmarks/train_throughput.py --env nav --methods base gacl --envs 128 1024 4096 --outer-steps 1 --repeats 2 --json "$OUT/train_nav.json" ;;
    train_nav_mjx) stage train_nav_mjx 330 python3 benchmarks/train_throughput.py --env nav --methods base gacl --envs 1024 4096 --outer-steps 1 --repeats 2 --set nav.collision=mjx --json "$OUT/train_nav_mjx.json" ;;
    train_quad_fast) stage train_quad_fast 200 python3 benchmarks/train_throughput.py --env quadruped --methods gacl --envs 4096 --outer-steps 1 --repeats 2 \
        --set quadruped.contacts=feet --set quadruped.solver_iterations=1 --set quadruped.ls_iterations=5 --json "$OUT/train_quad_fast.json" ;;
    train_quad) stage train_quad 300 python3 benchmarks/train_throughput.py --env quadruped --methods gacl --envs 4096 --outer-steps 1 --repeats 2 --json "$OUT/train_quad.json" ;;
    profile_nav128) stage profile_nav128 200 python3 benchmarks/train_throughput.py --env nav --methods base gacl --envs 128 --outer-steps 1 --repeats 1 \
        --trace /tmp/traces --json "$OUT/profile_nav128.json" ;;  # traces stay on the machine (too big to come back)
    cost_nav) stage cost_nav 150 python3 benchmarks/cost_split.py --env nav --envs 1024 --repeats 2 --json "$OUT/cost_nav.json" ;;
    *) echo "unknown stage $1 (curricula_nav base128 gacl128 env128 cmdbuf128 loops_base128 loops128 seeds128 cost_nav128 env_nav nav_variants quad_variants env_quad sharded_n1 train_nav train_nav_mjx train_quad_fast train_quad profile_nav128 cost_nav)"; return 2 ;;
  esac
}
for name in "${@:-env_nav nav_variants quad_variants env_quad sharded_n1 train_nav train_nav_mjx train_quad_fast train_quad profile_nav128 cost_nav}"; do
  for s in $name; do run_stage "$s"; done
done
echo done
