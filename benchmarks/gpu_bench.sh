#!/usr/bin/env bash
# One device-machine command of benchmarks (about 9 minutes on an H100): env throughput (nav,
# quadruped + brax ant) from 1k to 32k envs, whole-loop training throughput, the sharded path at
# N = 1 beside the plain one, and the cost split of one outer step. Run from the repo root with
# the wheels in .whl (see benchmarks/RESULTS.md); results land in $OUT (or ./bench_out).
# ppo_vs_brax.py (about 5 minutes at --outer-steps 100) is its own call.
set -u
. benchmarks/device_prelude.sh || exit 1
stage env_nav 120 python3 benchmarks/env_throughput.py --env nav --batch 1024 4096 16384 32768 --steps 20 --json "$OUT/env_nav.json"
stage env_quad 120 python3 benchmarks/env_throughput.py --env quadruped --batch 1024 4096 16384 --steps 20 --brax-ant --json "$OUT/env_quad.json"
stage train_nav 180 python3 benchmarks/train_throughput.py --env nav --methods base gacl --envs 128 1024 4096 --outer-steps 1 --repeats 2 --json "$OUT/train_nav.json"
stage sharded_n1 60 python3 benchmarks/train_throughput.py --env nav --methods gacl --envs 1024 --outer-steps 1 --repeats 3 --devices 1 --compare-plain --json "$OUT/sharded_n1.json"
stage cost_nav 60 python3 benchmarks/cost_split.py --env nav --envs 1024 --repeats 2 --json "$OUT/cost_nav.json"
