#!/usr/bin/env python3
"""Long fuzz run of the wire decoder: the mutators of tests/transport/wire_mutators.py, driven by
`random` (no hypothesis shrinking overhead), one seed per case so that any case is reproducible.

    .venv/bin/python scripts/fuzz_wire.py --cases 100000 --json out/fuzz_wire.json

Every case must either decode to a valid message or raise WireError, within --time-bound seconds
and under the memory bound of wire_mutators.memory_bound (tracemalloc peak). Prints a table
(cases, accepted, rejected by reason, crashes, bound violations, max time, peak memory, and the
same per mutator), writes the JSON summary, saves crashing inputs to --crash-dir, and exits 1 if
anything crashed or broke a bound.
"""

from __future__ import annotations

import argparse
import collections
import importlib.util
import json
import platform
import sys
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load_mutators():
    path = ROOT / "tests" / "transport" / "wire_mutators.py"
    spec = importlib.util.spec_from_file_location("_coko_wire_mutators", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def run(cases: int, seed: int, time_bound_s: float, trace_memory: bool, crash_dir: Path) -> dict:
    wm = load_mutators()
    corpus = wm.Corpus.build()
    for name, data in corpus.plain.items():  # warm up (lazy imports, caches): time steady-state decoding
        wm.decode_case(wm.Case("valid", name, data, None), trace_memory=False)
    results: collections.Counter[str] = collections.Counter()
    by_mutator: dict[str, collections.Counter[str]] = collections.defaultdict(collections.Counter)
    crashes: list[dict] = []
    over_time: list[dict] = []
    over_memory: list[dict] = []
    max_seconds, max_seconds_case = 0.0, None
    max_peak, max_peak_input = 0, 0
    started = time.perf_counter()
    for i in range(cases):
        case_seed = seed + i
        case = wm.make_case(corpus, wm.RandomChooser(case_seed))
        try:
            outcome = wm.decode_case(case, trace_memory=trace_memory)
        except Exception as exc:  # noqa: BLE001 - a crash is what we are looking for
            crash_dir.mkdir(parents=True, exist_ok=True)
            saved = crash_dir / f"case_{case_seed}.bin"
            saved.write_bytes(case.data)
            crashes.append({"seed": case_seed, "mutator": case.mutator, "base": case.base, "signed": case.secret is not None,
                            "error": f"{type(exc).__name__}: {str(exc)[:200]}", "input": str(saved),
                            "traceback": traceback.format_exc(limit=4)})
            results["CRASH"] += 1
            by_mutator[case.mutator.split("+")[0]]["CRASH"] += 1
            continue
        results[outcome.result] += 1
        by_mutator[case.mutator.split("+")[0]][outcome.result] += 1
        info = {"seed": case_seed, "mutator": case.mutator, "base": case.base, "bytes": len(case.data)}
        if outcome.seconds > max_seconds:
            max_seconds, max_seconds_case = outcome.seconds, info
        if outcome.seconds > time_bound_s:
            over_time.append(info | {"seconds": outcome.seconds})
        if outcome.peak_bytes > max_peak:
            max_peak, max_peak_input = outcome.peak_bytes, len(case.data)
        if trace_memory and outcome.peak_bytes > wm.memory_bound(len(case.data)):
            over_memory.append(info | {"peak_bytes": outcome.peak_bytes})
        if (i + 1) % 10000 == 0:
            print(f"  {i + 1} cases, {time.perf_counter() - started:.0f} s", file=sys.stderr, flush=True)
    accepted = results.get("accepted", 0)
    return {
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "python": platform.python_version(),
        "cases": cases,
        "seed": seed,
        "seconds": round(time.perf_counter() - started, 1),
        "accepted": accepted,
        "rejected": cases - accepted - len(crashes),
        "rejected_by_reason": dict(sorted(((k, v) for k, v in results.items() if k not in ("accepted", "CRASH")), key=lambda kv: -kv[1])),
        "crashes": len(crashes),
        "crash_cases": crashes[:50],
        "time_bound_s": time_bound_s,
        "over_time_bound": len(over_time),
        "memory_traced": trace_memory,
        "memory_bound": "6 x input bytes + 512 KiB",
        "over_memory_bound": len(over_memory),
        "bound_violations": (over_time + over_memory)[:50],
        "max_seconds_per_case": round(max_seconds, 6),
        "slowest_case": max_seconds_case,
        "peak_memory_bytes": max_peak,
        "peak_memory_input_bytes": max_peak_input,
        "by_mutator": {m: dict(sorted(c.items(), key=lambda kv: -kv[1])) for m, c in sorted(by_mutator.items())},
    }


def print_table(summary: dict) -> None:
    rows = [
        ("cases run", f"{summary['cases']}"),
        ("accepted (valid messages)", f"{summary['accepted']}"),
        ("rejected (WireError)", f"{summary['rejected']}"),
        *((f"  {reason}", f"{n}") for reason, n in summary["rejected_by_reason"].items()),
        ("crashes (any other exception)", f"{summary['crashes']}"),
        (f"over the time bound ({summary['time_bound_s']:g} s)", f"{summary['over_time_bound']}"),
        (f"over the memory bound ({summary['memory_bound']})", f"{summary['over_memory_bound']}" if summary["memory_traced"] else "not traced"),
        ("max time per case", f"{summary['max_seconds_per_case'] * 1e3:.2f} ms"),
        ("peak memory of one decode (tracemalloc)",
         f"{summary['peak_memory_bytes'] / 1024:.0f} KiB (input {summary['peak_memory_input_bytes'] / 1024:.0f} KiB)"),
        ("wall time", f"{summary['seconds']:.0f} s"),
    ]
    width = max(len(r[0]) for r in rows)
    print(f"\n{'':-<{width + 14}}")
    for label, value in rows:
        print(f"{label:<{width}}  {value:>10}")
    print(f"{'':-<{width + 14}}\n")
    reasons = sorted({r for c in summary["by_mutator"].values() for r in c}, key=lambda r: (r != "accepted", r))
    print("per mutator (rows) and outcome (columns):")
    print(f"{'mutator':<17}" + "".join(f"{r[:11]:>12}" for r in reasons))
    for mutator, counts in summary["by_mutator"].items():
        print(f"{mutator:<17}" + "".join(f"{counts.get(r, 0):>12}" for r in reasons))
    for crash in summary["crash_cases"][:10]:
        print(f"CRASH seed {crash['seed']} ({crash['mutator']} on {crash['base']}): {crash['error']}  input: {crash['input']}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", type=int, default=100_000)
    parser.add_argument("--seed", type=int, default=0, help="case i uses seed + i")
    parser.add_argument("--time-bound", type=float, default=2.0, help="seconds one decode may take")
    parser.add_argument("--no-memory", action="store_true", help="skip tracemalloc (faster; no memory bound checked)")
    parser.add_argument("--json", type=Path, default=ROOT / "out" / "fuzz_wire.json", help="where to write the summary")
    parser.add_argument("--crash-dir", type=Path, default=ROOT / "out" / "fuzz_wire_crashes")
    args = parser.parse_args()
    if args.cases < 1:
        parser.error("--cases must be at least 1")
    summary = run(args.cases, args.seed, args.time_bound, not args.no_memory, args.crash_dir)
    print_table(summary)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(summary, indent=1) + "\n")
    print(f"summary: {args.json}")
    failed = summary["crashes"] or summary["over_time_bound"] or summary["over_memory_bound"]
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
