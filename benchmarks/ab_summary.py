"""Summary of a `benchmarks/ab_revisions.sh` run: best (median) over the rounds, before vs after.

    .venv/bin/python benchmarks/ab_summary.py /tmp/ab            # every timing of every row
    .venv/bin/python benchmarks/ab_summary.py /tmp/ab --match "mapping iteration"

Reads OUT_DIR/before-<round>.out and OUT_DIR/after-<round>.out, each the --json output of one
benchmark run (a list of rows, or an object with "rows"), as bm_mapping_step.py, bm_raster.py and
bm_agent.py print it. A row is named by its text fields and its size fields (n, width, height);
every number under a key ending in "_ms", "ms", "fps" or "seconds", or under "s_per_frame" (nested
objects included), is a timing. Prints one markdown table: per row and timing, the best and the median over the rounds of
each revision and their ratio (before / after, so above 1 means faster after; for frames per second
the ratio is after / before).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

SIZE_FIELDS = ("n", "width", "height", "frames")
TIMING_SUFFIXES = ("_ms", "ms", "fps", "seconds")


def _rows(path: Path) -> list[dict]:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise SystemExit(f"ab_summary: {path} is not a benchmark's JSON output ({exc})") from None
    rows = data.get("rows") if isinstance(data, dict) else data
    if not isinstance(rows, list):
        raise SystemExit(f"ab_summary: {path} has no list of rows")
    return [r for r in rows if isinstance(r, dict)]


def _name(row: dict) -> str:
    text = [str(v) for k, v in row.items() if isinstance(v, str) and k not in ("status",)]
    size = [f"{k}={row[k]}" for k in SIZE_FIELDS if k in row]
    return ", ".join(text + size)


def _timings(obj: dict, prefix: str = "") -> dict[str, float]:
    out: dict[str, float] = {}
    for k, v in obj.items():
        if k == "machine":
            continue
        path = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_timings(v, path + "."))
        elif isinstance(v, (int, float)) and not isinstance(v, bool) and (
            path.endswith(TIMING_SUFFIXES) or path.startswith("s_per_frame.")):
            out[path] = float(v)
    return out


def collect(out_dir: Path, label: str) -> dict[tuple[str, str], list[float]]:
    files = sorted(out_dir.glob(f"{label}-*.out"))
    if not files:
        raise SystemExit(f"ab_summary: no {label}-<round>.out in {out_dir}")
    values: dict[tuple[str, str], list[float]] = {}
    for f in files:
        for row in _rows(f):
            for path, v in _timings(row).items():
                values.setdefault((_name(row), path), []).append(v)
    return values


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out_dir", type=Path)
    ap.add_argument("--match", default="", help="only rows whose name contains this text")
    args = ap.parse_args(argv)
    before, after = collect(args.out_dir, "before"), collect(args.out_dir, "after")
    print(f"{args.out_dir}: best (median) over {len(list(args.out_dir.glob('before-*.out')))} rounds per revision")
    print()
    print("| row | timing | before | after | ratio |")
    print("|---|---|---|---|---|")
    for key in before:
        if key not in after or args.match not in key[0]:
            continue
        b, a = before[key], after[key]
        higher_is_better = key[1].endswith("fps")
        best_b, best_a = (max(b), max(a)) if higher_is_better else (min(b), min(a))
        ratio = best_a / best_b if higher_is_better else best_b / best_a
        print(f"| {key[0]} | {key[1]} | {best_b:.2f} ({statistics.median(b):.2f}) | "
              f"{best_a:.2f} ({statistics.median(a):.2f}) | {ratio:.2f}x |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
