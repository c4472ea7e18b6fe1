#!/usr/bin/env bash
# The device-machine benchmarks as named stages, so that one call can run one or two of them
# (the device tool's calls are often refused or taken back: short calls lose less). Run from the
# repo root with the wheels in .whl (see benchmarks/RESULTS.md); results land in $OUT (or
# ./bench_out). Limits are from H100/H200 compile times (GACL at 1024 envs: ~60 s per program).
#   benchmarks/gpu_bench.sh env_nav train_nav             # about 6 minutes
#   benchmarks/gpu_bench.sh                               # every stage, about 20 minutes (several calls)
# ppo_vs_brax.py (about 5 minutes at --outer-steps 100) and curricula_nav (about 8) are their own calls;
# benchmarks/perf_call.sh is issue 28's call (the LiDAR scan beside its reference), and
# benchmarks/investigations/gpu_investigations.sh holds issue 7's 128-env investigations.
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
run_stage() {
  case $1 in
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
    *) echo "unknown stage $1 (curricula_nav env_nav nav_variants quad_variants env_quad sharded_n1 train_nav train_nav_mjx train_quad_fast train_quad)"; return 2 ;;
  esac
}
for name in "${@:-env_nav nav_variants quad_variants env_quad sharded_n1 train_nav train_nav_mjx train_quad_fast train_quad}"; do
  for s in $name; do run_stage "$s"; done
done
echo done
