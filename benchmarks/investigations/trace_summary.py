"""What a `jax.profiler` trace says about where the time goes: device ops, busy share, top ops.

    python benchmarks/investigations/trace_summary.py TRACE_DIR [--per N] [--top 10]

Reads the newest `*.trace.json.gz` under TRACE_DIR (what `jax.profiler.trace(dir)` writes) and
sums the device timeline (`device_ops`): on a GPU the kernels and copies on the streams of every
`/device:*` process; on the CPU backend the XLA executor threads of the host. Reported:

  ops             device ops (kernels, copies) in the trace, and per `--per` unit (e.g. per
                  outer step)
  busy_s          the union of the ops' intervals per device (overlapping streams count once)
  span_s          first op start to last op end
  busy_share      busy_s / span_s: near 1, the device is the bound (FLOPs or bytes); far below
                  1, it waits on launches and host round trips (a latency-bound program, where
                  fewer, larger ops or fewer loop iterations help)
  mean_op_us      busy time per op
  host_syncs      device-to-host copies (on a GPU every `while` iteration copies its predicate)
  top             the ops with the most summed time: name, count, seconds, share of busy_s

On a GPU a traced program runs op by op: XLA switches its command buffers (CUDA graphs of
fusions, library calls and conditionals, on by default) off while a profile is active, unless
XLA_FLAGS has --xla_enable_command_buffers_during_profiling=true. The counts are then launches
in op-by-op mode and the trace's times are not the untraced run's; time the untraced program
beside it (benchmarks/train_throughput.py and cost_split.py do).

Parsed by hand: the profiler's own viewers (TensorBoard's profile plugin, xprof) are not in the
GPU image, and the trace's JSON events (ph "X": ts and dur in microseconds) are all this needs.
"""
from __future__ import annotations

import argparse
import collections
import gzip
import json
import pathlib
import re
import sys

from gacl_jax import cli


# event names of the CPU backend that are no op: its executor's and its thread pools' bookkeeping
CPU_BOOKKEEPING = ("ThunkExecutor", "ThreadpoolListener", "SlinkyThreadPool")


def load_events(trace_dir: str | pathlib.Path) -> list[dict]:
    """The events of the newest `*.trace.json.gz` under trace_dir."""
    paths = sorted(pathlib.Path(trace_dir).rglob("*.trace.json.gz"), key=lambda p: p.stat().st_mtime)
    if not paths:
        raise FileNotFoundError(f"no *.trace.json.gz under {trace_dir} (was it written by jax.profiler.trace?)")
    with gzip.open(paths[-1], "rt") as f:
        data = json.load(f)
    return data["traceEvents"] if isinstance(data, dict) else data


def device_ops(events: list[dict]) -> dict[str, list[dict]]:
    """{device: its ops}: the leaf complete ("X") events of each `/device:*` process (on a GPU,
    of its "Stream ..." threads, where kernels and copies run, when it has such threads), or,
    with no device process (the CPU backend), of the host's XLA executor threads (names with
    "XLA" or "PjRt"; their "end: ..." markers and the bookkeeping of the executor and of its
    thread pools, CPU_BOOKKEEPING, dropped). Leaf: an event that contains no other event of its
    thread (a `while` or an executable wrapping its ops is not itself an op)."""
    procs = {e["pid"]: e["args"]["name"] for e in events if e.get("ph") == "M" and e.get("name") == "process_name"}
    threads = {(e["pid"], e["tid"]): e["args"]["name"] for e in events
               if e.get("ph") == "M" and e.get("name") == "thread_name"}
    per_thread: dict[tuple, list[dict]] = collections.defaultdict(list)
    for e in events:
        if e.get("ph") == "X" and "dur" in e and not e.get("name", "").startswith("end: "):
            per_thread[(e["pid"], e["tid"])].append(e)
    device = {t: evs for t, evs in per_thread.items() if procs.get(t[0], "").startswith("/device:")}
    streams = {t: evs for t, evs in device.items() if threads.get(t, "").startswith("Stream")}
    chosen = streams or device or {  # the CPU backend: its executor's own bookkeeping is no op
        t: [e for e in evs if not e["name"].startswith(CPU_BOOKKEEPING)] for t, evs in per_thread.items()
        if "XLA" in threads.get(t, "") or "PjRt" in threads.get(t, "")}
    out: dict[str, list[dict]] = collections.defaultdict(list)
    for t, evs in chosen.items():
        name = procs.get(t[0], "host") if device else f"{procs.get(t[0], 'host')}:{threads.get(t, t[1])}"
        out[name] += leaves(evs)
    return dict(out)


def leaves(evs: list[dict]) -> list[dict]:
    """The events of one thread that contain no other of its events."""
    evs = sorted(evs, key=lambda e: (e["ts"], -e["dur"]))
    return [e for e, nxt in zip(evs, evs[1:] + [None])
            if nxt is None or nxt["ts"] >= e["ts"] + e["dur"]]


def union_length(intervals: list[tuple[float, float]]) -> float:
    """Total length covered by [start, end) intervals (overlaps counted once)."""
    total, reach = 0.0, None
    for start, end in sorted(intervals):
        if reach is None or start > reach:
            total += end - start
            reach = end
        elif end > reach:
            total += end - reach
            reach = end
    return total


def op_kind(name: str) -> str:
    """An op's name without XLA's numeric suffixes (fusion.123 -> fusion, loop_add_fusion_4 ->
    loop_add_fusion), so that the copies of one kind of op add up."""
    return re.sub(r"([._]\d+)+$", "", name)


def hlo_sources(hlo_text: str) -> dict[str, str]:
    """{instruction name: "file:line (function)"} of a compiled module (`compiled.as_text()`):
    the Python line that made each instruction (a fusion: its root's), read from the module's
    FileNames, FunctionNames, FileLocations and StackFrames tables and each instruction's
    `stack_frame_id`; JAX records the innermost frame outside itself, so a line of ours or of
    MJX's. Only each instruction's own frame is read, not the chain of its parents."""
    tables: dict[str, dict[int, str]] = {}
    section = None
    for line in hlo_text.splitlines():
        if line in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
            section = tables.setdefault(line, {})
            continue
        entry = re.match(r"(\d+) (.*)$", line) if section is not None else None
        if entry is None:
            section = None
            continue
        section[int(entry.group(1))] = entry.group(2).strip('"')

    def field(text: str, name: str) -> int:
        return int(re.search(rf"\b{name}=(\d+)", text).group(1))

    files, functions = tables.get("FileNames", {}), tables.get("FunctionNames", {})
    places = {}
    for i, text in tables.get("FileLocations", {}).items():
        path = files.get(field(text, "file_name_id"), "?")
        places[i] = f"{'/'.join(path.split('/')[-2:])}:{field(text, 'line')} ({functions.get(field(text, 'function_name_id'), '?')})"
    frames = {i: places.get(field(text, "file_location_id"), "?") for i, text in tables.get("StackFrames", {}).items()}
    out = {}
    for match in re.finditer(r"^\s*(?:ROOT )?%([\w.\-]+) = .*stack_frame_id=(\d+)", hlo_text, re.MULTILINE):
        out[match.group(1)] = frames.get(int(match.group(2)), "?")
    return out


def _ranked(ops: list[dict], key, top: int) -> list[tuple[str, int, float]]:
    """(group, op count, summed microseconds) of the ops grouped by `key(op)`, the costliest
    `top` first."""
    totals: dict[str, list[float]] = collections.defaultdict(lambda: [0, 0.0])
    for e in ops:
        group = totals[key(e)]
        group[0] += 1
        group[1] += e["dur"]
    return [(k, c, d) for k, (c, d) in sorted(totals.items(), key=lambda kv: -kv[1][1])[:top]]


def by_source(events: list[dict], sources: dict[str, str], top: int = 12) -> list[dict]:
    """The device ops' time summed per source line (`hlo_sources`), the costliest first: an op
    is looked up by its `hlo_op` argument or its name (a GPU kernel is named after its fusion,
    '.' written '_'); ops of no known instruction sum under "(other)"."""
    return _source_ranking([e for evs in device_ops(events).values() for e in evs], sources, top)


def _source_ranking(ops: list[dict], sources: dict[str, str], top: int) -> list[dict]:
    """`by_source` of the device ops themselves; shares of their summed time."""
    lookup = dict(sources)
    lookup.update({name.replace(".", "_"): where for name, where in sources.items()})

    def where(e: dict) -> str:
        return lookup.get(e.get("args", {}).get("hlo_op", e["name"]), lookup.get(e["name"], "(other)"))

    summed = sum(e["dur"] for e in ops)
    return [{"source": k, "count": c, "s": d * 1e-6, "share": d / summed if summed else 0.0}
            for k, c, d in _ranked(ops, where, top)]


def summarise(events: list[dict], per: float = 1.0, top: int = 10, sources: dict[str, str] | None = None) -> dict:
    """The ops, busy time and costliest op kinds of a trace (see the module's docstring); with
    `sources` (`hlo_sources` of the traced module), also its costliest source lines."""
    ops = device_ops(events)
    if not ops:
        raise ValueError("the trace holds no device ops (did the traced program run inside the trace?)")
    all_ops = [e for evs in ops.values() for e in evs]
    busy_us = sum(union_length([(e["ts"], e["ts"] + e["dur"]) for e in evs]) for evs in ops.values())
    span_us = max(e["ts"] + e["dur"] for e in all_ops) - min(e["ts"] for e in all_ops)
    syncs = sum(1 for e in all_ops if re.search(r"memcpy.?d(evice)?to?h|d2h", e["name"], re.IGNORECASE))
    return {"devices": sorted(ops), "ops": len(all_ops), "ops_per_unit": len(all_ops) / per,
            "busy_s": busy_us * 1e-6, "span_s": span_us * 1e-6,
            "busy_share": busy_us / (span_us * len(ops)) if span_us > 0 else 0.0,
            "mean_op_us": busy_us / len(all_ops), "host_syncs": syncs, "host_syncs_per_unit": syncs / per,
            "top": [{"op": k, "count": c, "s": d * 1e-6, "share": d / busy_us if busy_us else 0.0}
                    for k, c, d in _ranked(all_ops, lambda e: op_kind(e["name"]), top)],
            "top_sources": None if sources is None else _source_ranking(all_ops, sources, top)}


def format_summary(s: dict, unit: str = "unit") -> str:
    lines = [f"{s['ops']:,} device ops ({s['ops_per_unit']:,.0f} per {unit}), busy {s['busy_s']:.3f} s of "
             f"{s['span_s']:.3f} s ({100 * s['busy_share']:.0f} %), {s['mean_op_us']:.1f} us per op, "
             f"{s['host_syncs']:,} device-to-host copies ({s['host_syncs_per_unit']:,.0f} per {unit})"]
    lines += [f"  {t['share']:6.1%} {t['s']:8.3f} s {t['count']:>8,} x {t['op']}" for t in s["top"]]
    if s.get("top_sources"):
        lines.append("  by source line (ops summed; shares of the ops' summed time):")
        lines += [f"  {t['share']:6.1%} {t['s']:8.3f} s {t['count']:>8,} x {t['source']}" for t in s["top_sources"]]
    return "\n".join(lines)


@cli.entry_point
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("trace_dir")
    p.add_argument("--per", type=cli.positive_float, default=1.0, help="divide the op counts by this (e.g. outer steps traced)")
    p.add_argument("--top", type=cli.positive_int, default=10)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    s = summarise(load_events(args.trace_dir), args.per, args.top)
    print(format_summary(s))
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(s, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
