#!/usr/bin/env bash
# One device-machine command of benchmarks: env throughput (nav, quadruped + brax ant) and
# whole-loop training throughput. Run from the repo root with the wheels in .whl (see
# benchmarks/RESULTS.md); results land in $OUT (or ./bench_out).
set -u
. benchmarks/device_prelude.sh || exit 1
stage env_nav 170 python3 benchmarks/env_throughput.py --env nav --batch 128 512 --steps 20 --json "$OUT/env_nav.json"
stage env_quad 170 python3 benchmarks/env_throughput.py --env quadruped --batch 128 512 --steps 20 --brax-ant --json "$OUT/env_quad.json"
stage train_nav 230 python3 benchmarks/train_throughput.py --env nav --methods gacl base --envs 128 512 --outer-steps 2 --repeats 2 --json "$OUT/train_nav.json"
