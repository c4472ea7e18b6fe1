"""The loops of a compiled training chunk and what one env step runs of them.

    python benchmarks/investigations/loop_census.py --env nav --method base [--preset quick --envs 8 --rollout-steps 7]

Lists every `while` of the optimised HLO of `train.run(state, 1)` with its nesting, its known
trip count (or "data-dependent") and its op name, then counts per env step (the loops nested in
the rollout's scan, found as the loop of trip count --rollout-steps that holds the most loops):

  body_runs        iterations of known-count loops (trip counts multiplied down the nesting)
  predicate_checks data-dependent loops met (each checks its predicate at least once); loops
                   nested inside one run only when it does, and are not counted

Why: on a GPU with XLA's default command buffers the straight-line fusions between loop
boundaries run as CUDA graphs, but every `while` iteration is driven from the host and every
check of a data-dependent loop copies its predicate to the host, which drains the stream
(`xla_gpu_enable_command_buffer=+WHILE` moves whole loops onto the device). So at a
latency-bound batch these two counts, not the FLOPs, say what an env step costs. Read them on
the backend that runs the program (XLA's unrolling differs per backend); on the CPU, jax
lowers random bits as rolled 5-iteration threefry loops that a GPU does not have, and those
are listed apart (`random_bit_loops`), not counted.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import re
import sys
from dataclasses import dataclass, field

from gacl_jax import cli

# jax.random's jitted helpers: a loop under one of them is the CPU lowering's rolled threefry
RANDOM_BITS = re.compile(r"jit\((_threefry\w*|_uniform|_normal\w*|_randint|_shuffle|_bernoulli|_gumbel|"
                         r"_random_bits|_categorical|_truncated_normal)\)")


@dataclass
class Loop:
    """One `while` of the HLO: trip None when data-dependent; children nest in its body."""
    trip: int | None
    op_name: str
    source: str  # innermost call site, "file:line (function)", "" where the HLO keeps none
    children: list["Loop"] = field(default_factory=list)

    @property
    def random_bits(self) -> bool:
        return self.trip is not None and not self.children and bool(RANDOM_BITS.search(self.op_name))

    def count(self) -> int:
        return 1 + sum(c.count() for c in self.children)


def source_locations(hlo_text: str) -> dict[str, str]:
    """stack_frame_id -> "file:line (function)" of the frame itself (its innermost call site),
    from the FileNames / FunctionNames / FileLocations / StackFrames tables of the HLO text."""
    tables, current = {}, None
    for line in hlo_text.splitlines():
        if line in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
            current = tables.setdefault(line, {})
        elif current is not None and re.match(r"^\d+ ", line):
            index, value = line.split(" ", 1)
            current[index] = value
        else:
            current = None
    files, functions = tables.get("FileNames", {}), tables.get("FunctionNames", {})
    locations = {}
    for index, value in tables.get("FileLocations", {}).items():
        f, fn, ln = (re.search(rf"{k}=(\d+)", value) for k in ("file_name_id", "function_name_id", "line"))
        if f and fn and ln:
            path = "/".join(files.get(f.group(1), "?").strip('"').split("/")[-2:])
            function = functions.get(fn.group(1), "").strip('"')
            locations[index] = f"{path}:{ln.group(1)} ({function})"
    frames = {}
    for index, value in tables.get("StackFrames", {}).items():
        loc = re.search(r"file_location_id=(\d+)", value)
        frames[index] = locations.get(loc.group(1), "") if loc else ""
    return frames


def loop_tree(hlo_text: str) -> list[Loop]:
    """The `while` loops of optimised HLO text (`compiled.as_text()`), as trees from the entry."""
    frames = source_locations(hlo_text)
    computations, current = {}, None
    for line in hlo_text.splitlines():
        head = re.match(r"^(?:ENTRY )?(%[\w.\-]+) .*\{\s*$", line)
        if head:
            current = head.group(1)
            computations[current] = {"entry": line.startswith("ENTRY"), "lines": []}
        elif current is not None:
            computations[current]["lines"].append(line)

    def loops_in(computation: str, seen: set) -> list[Loop]:
        found = []
        for line in computations.get(computation, {"lines": []})["lines"]:
            for callee in re.findall(r"(?:body|condition|calls|to_apply)=(%[\w.\-]+)", line) + \
                    [c for group in re.findall(r"branch_computations=\{([^}]*)\}", line)
                     for c in re.findall(r"%[\w.\-]+", group)]:
                if callee in seen:
                    continue
                seen.add(callee)
                if re.search(r"\bwhile\(", line) and f"body={callee}" in line:
                    trip = re.search(r'"known_trip_count":\{"n":"(\d+)"', line)
                    op = re.search(r'op_name="([^"]*)"', line)
                    frame = re.search(r"stack_frame_id=(\d+)", line)
                    found.append(Loop(int(trip.group(1)) if trip else None, op.group(1) if op else "",
                                      frames.get(frame.group(1), "") if frame else "", loops_in(callee, seen)))
                else:
                    found.extend(loops_in(callee, seen))
        return found

    entry = next(name for name, c in computations.items() if c["entry"])
    return loops_in(entry, set())


def per_step(roots: list[Loop], rollout_steps: int) -> dict:
    """body_runs, predicate_checks and random_bit_loops of one env step: inside the loop of trip
    count `rollout_steps` that holds the most loops."""
    def walk(loops):
        for loop in loops:
            yield loop
            yield from walk(loop.children)

    candidates = [loop for loop in walk(roots) if loop.trip == rollout_steps]
    if not candidates:
        raise ValueError(f"no loop of trip count {rollout_steps} (the rollout's scan) in the program")
    rollout = max(candidates, key=Loop.count)
    counts = {"body_runs": 1, "predicate_checks": 0, "random_bit_loops": 0}  # 1: the rollout's own body

    def visit(loops, runs):
        for loop in loops:
            if loop.random_bits:
                counts["random_bit_loops"] += 1
            elif loop.trip is None:
                counts["predicate_checks"] += runs
            else:
                counts["body_runs"] += runs * loop.trip
                visit(loop.children, runs * loop.trip)

    visit(rollout.children, 1)
    return counts


def format_tree(loops: list[Loop], depth: int = 0) -> str:
    lines = []
    for loop in loops:
        trip = "data-dependent" if loop.trip is None else f"{loop.trip} iterations"
        tag = "  (random bits, CPU lowering)" if loop.random_bits else ""
        lines.append(f"{'  ' * depth}{trip}{tag}  {loop.source or loop.op_name[-70:]}")
        if loop.children:
            lines.append(format_tree(loop.children, depth + 1))
    return "\n".join(lines)


def census(env: str, method: str, num_envs: int, rollout_steps: int, preset: str = "quick",
           overrides: dict | None = None) -> dict:
    """The loop tree and per-step counts of `train.run(state, 1)` at the preset's sizes."""
    import jax

    import gacl_jax as gj

    cfg = gj.Config.preset(env, preset, method=method, num_envs=num_envs, rollout_steps=rollout_steps,
                           num_outer_steps=2, **(overrides or {}))
    train = gj.make_train(cfg)
    state = jax.eval_shape(train.init, jax.random.PRNGKey(0))  # shapes are all the compile needs
    hlo = jax.jit(lambda s: train.run(s, 1)).lower(state).compile().as_text()
    roots = loop_tree(hlo)
    return {"env": env, "method": method, "preset": preset, "num_envs": num_envs, "rollout_steps": rollout_steps,
            "backend": jax.default_backend(), "tree": format_tree(roots), **per_step(roots, rollout_steps)}


@cli.entry_point
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="nav", choices=["nav", "quadruped"])
    p.add_argument("--method", default="base")
    p.add_argument("--preset", default="quick", choices=["tiny", "quick", "session", "paper"])
    p.add_argument("--envs", type=cli.positive_int, default=8)
    p.add_argument("--rollout-steps", type=cli.positive_int, default=7,
                   help="T; pick one no other loop has (the rollout's scan is found by it)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="dotted config override")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    import gacl_jax as gj
    from gacl_jax.config import parse_overrides

    try:  # a bad field or value fails here, before any compile
        overrides = parse_overrides(args.set)
        gj.Config.preset(args.env, args.preset, **overrides)
    except gj.ConfigError as e:
        p.error(str(e))
    result = census(args.env, args.method, args.envs, args.rollout_steps, args.preset, overrides)
    print(result["tree"])
    print(f"per env step ({result['backend']}): {result['body_runs']} loop-body runs, "
          f"{result['predicate_checks']} data-dependent predicate checks "
          f"({result['random_bit_loops']} random-bit loops of the CPU lowering not counted)")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    cli.set_xla_defaults()
    sys.exit(main())
