#!/usr/bin/env python3
"""Long fuzz run of the quantized Gaussian codec's decoder (cokoslam.transport.gaussian_codec), in
the manner of scripts/fuzz_wire.py: `random`-driven mutators, one seed per case (any case is
reproducible with --seed SEED --cases 1), every input either decodes or raises WireError.

    .venv/bin/python benchmarks/fuzz_gaussian_codec.py --cases 100000 [--json out/fuzz_gaussian_codec.json]

Corpus: blocks of 0, 1, 7, 300 and 2000 synthetic Gaussians at five bit-width settings (Morton and
not). Mutators: bit flips, byte overwrites, truncation, appended bytes, header fields set to
boundary or random values (counts, widths, flags, ranges incl. NaN/Inf, declared sizes), random
bytes behind a valid header, and valid LZMA2 streams of random or all-ones planes of the declared
size (so that the column checks run), plus zip bombs. Accepted outputs are checked too: the right
shapes, float32, finite, unit quaternions, means inside the declared box. Exits 1 on any crash.
"""

from __future__ import annotations

import argparse
import collections
import json
import lzma
import platform
import random
import sys
import time
import traceback
from pathlib import Path

import numpy as np

from cokoslam.transport import gaussian_codec as gc
from cokoslam.transport.gaussian_codec import CodecSettings, decode_gaussians, encode_gaussians
from cokoslam.transport.limits import WireError

H = gc._HEADER
SETTINGS = [CodecSettings(), CodecSettings(morton=False), CodecSettings(1, 2, 1, 1, 1), CodecSettings(21, 15, 16, 16, 16),
            CodecSettings(12, 8, 6, 6, 6)]


def synthetic(n: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"means": rng.normal(0, 3, (n, 3)).astype(np.float32), "quats": rng.normal(size=(n, 4)).astype(np.float32),
            "log_scales": rng.uniform(-7, -2, (n, 3)).astype(np.float32), "opacity_logits": rng.uniform(-4, 14, n).astype(np.float32),
            "f_dc": rng.uniform(-2.5, 1.5, (n, 3)).astype(np.float32)}


def build_corpus() -> list[tuple[str, bytes, int]]:
    corpus = []
    for i, s in enumerate(SETTINGS):
        for n in (0, 1, 7, 300, 2000):
            corpus.append((f"s{i}n{n}", encode_gaussians(synthetic(n, 100 * i + n), s), n))
    return corpus


FIELD_VALUES = {  # index in the header struct -> candidate values
    2: [0, 1, 2, 255], 3: [0, 1, 2, 2**31, 2**32 - 1, 4_000_001], 4: [0, 1, 21, 22, 64, 255], 5: [0, 1, 2, 15, 16, 255],
    6: [0, 1, 16, 17], 7: [0, 1, 16, 17], 8: [0, 1, 16, 17, 255], 9: [0, 1], 20: [0, 1, 2**32 - 1],
}
FLOATS = [0.0, -0.0, 1.0, -1.0, 1e6, -1e6, 1.1e6, -60.0, 20.0, 3.4e38, -3.4e38, float("nan"), float("inf"), float("-inf"), 1e-45]


def mutate(rng: random.Random, corpus) -> tuple[str, bytes]:
    name, data, n = rng.choice(corpus)
    m = rng.randrange(10)
    if m == 0:  # bit flips
        b = bytearray(data)
        for _ in range(rng.randint(1, 8)):
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
        return "bitflip", bytes(b)
    if m == 1:  # byte overwrites, biased towards the header
        b = bytearray(data)
        for _ in range(rng.randint(1, 4)):
            i = rng.randrange(min(len(b), H.size + 16)) if rng.random() < 0.6 else rng.randrange(len(b))
            b[i] = rng.randrange(256)
        return "overwrite", bytes(b)
    if m == 2:
        return "truncate", data[: rng.randrange(len(data))]
    if m == 3:
        return "append", data + bytes(rng.randrange(256) for _ in range(rng.randint(1, 64)))
    if m in (4, 5):  # header fields
        f = list(H.unpack_from(data, 0))
        for _ in range(rng.randint(1, 3)):
            i = rng.choice([2, 3, 4, 5, 6, 7, 8, 9, 20] + list(range(10, 20)))
            if i >= 10 and i < 20:
                f[i] = rng.choice(FLOATS) if rng.random() < 0.7 else rng.uniform(-100, 100)
            elif rng.random() < 0.7:
                f[i] = rng.choice(FIELD_VALUES[i])
            else:
                f[i] = rng.randrange(2**32 if i in (3, 20) else 256)
        return "header", H.pack(*f) + data[H.size :]
    if m == 6:  # random bytes behind a valid header
        return "random_stream", data[: H.size] + bytes(rng.randrange(256) for _ in range(rng.randint(0, 512)))
    if m == 7:  # valid stream of random planes of the declared size: reaches the column checks
        size = H.unpack_from(data, 0)[20]
        planes = np.random.default_rng(rng.randrange(2**32)).integers(0, 256, size, dtype=np.uint8)
        if rng.random() < 0.5:  # mostly small values, some columns valid
            planes = (planes & rng.choice([0x00, 0x01, 0x03, 0x7F])).astype(np.uint8)
        return "random_planes", data[: H.size] + lzma.compress(planes.tobytes(), format=lzma.FORMAT_RAW, filters=gc._FILTERS)
    if m == 8:  # all-ones or all-zero planes, or the declared size off by some bytes
        size = H.unpack_from(data, 0)[20] + rng.choice([0, 0, -1, 1, 100])
        fill = rng.choice([b"\x00", b"\xff"])
        return "fill_planes", data[: H.size] + lzma.compress(fill * max(size, 0), format=lzma.FORMAT_RAW, filters=gc._FILTERS)
    # m == 9: pure random bytes, sometimes with the magic
    tail = bytes(rng.randrange(256) for _ in range(rng.randint(0, 128)))
    return "random", (gc.MAGIC + bytes([gc.CODEC_VERSION]) + tail) if rng.random() < 0.5 else tail


def check_output(data: bytes, out: dict) -> None:
    """An accepted block must decode to what a consumer can use."""
    h = gc.inspect(data)
    n = h["n"]
    shapes = {"means": (n, 3), "quats": (n, 4), "log_scales": (n, 3), "opacity_logits": (n,), "f_dc": (n, 3)}
    for k, shape in shapes.items():
        a = out[k]
        if a.shape != shape or a.dtype != np.float32 or not np.isfinite(a).all():
            raise AssertionError(f"accepted block gave a bad {k}: {a.shape} {a.dtype}")
    if n:
        if not np.allclose(np.linalg.norm(out["quats"], axis=1), 1, atol=1e-5):
            raise AssertionError("accepted block gave non-unit quaternions")
        lo, hi = h["bbox_lo"], h["bbox_hi"]
        tol = 1e-5 * (1 + np.abs(np.concatenate([lo, hi])).max())
        if (out["means"] < lo - tol).any() or (out["means"] > hi + tol).any():
            raise AssertionError("accepted block gave means outside its box")


def run(cases: int, seed: int, crash_dir: Path) -> dict:
    corpus = build_corpus()
    for _, data, _ in corpus:  # the corpus itself decodes
        check_output(data, decode_gaussians(data))
    bomb = corpus[3][1][: H.size] + lzma.compress(bytes(64 * 1024 * 1024), format=lzma.FORMAT_RAW, filters=gc._FILTERS)
    results: collections.Counter[str] = collections.Counter()
    by_mutator: dict[str, collections.Counter[str]] = collections.defaultdict(collections.Counter)
    crashes, max_s = [], 0.0
    started = time.perf_counter()
    for i in range(cases):
        rng = random.Random(seed + i)
        mutator, data = ("bomb", bomb) if i % 1000 == 999 else mutate(rng, corpus)
        t = time.perf_counter()
        try:
            out = decode_gaussians(data)
            check_output(data, out)
            outcome = "accepted"
        except WireError as exc:
            outcome = f"rejected:{exc.reason}"
        except Exception as exc:  # noqa: BLE001 - a crash is what we are looking for
            crash_dir.mkdir(parents=True, exist_ok=True)
            saved = crash_dir / f"case_{seed + i}.bin"
            saved.write_bytes(data)
            crashes.append({"seed": seed + i, "mutator": mutator, "error": f"{type(exc).__name__}: {str(exc)[:200]}", "input": str(saved),
                            "traceback": traceback.format_exc(limit=4)})
            outcome = "CRASH"
        max_s = max(max_s, time.perf_counter() - t)
        results[outcome] += 1
        by_mutator[mutator][outcome] += 1
        if (i + 1) % 10000 == 0:
            print(f"  {i + 1} cases, {time.perf_counter() - started:.0f} s", file=sys.stderr, flush=True)
    return {"cases": cases, "seed": seed, "seconds": time.perf_counter() - started, "max_case_seconds": max_s,
            "crashes": len(crashes), "results": dict(results.most_common()),
            "by_mutator": {k: dict(v.most_common()) for k, v in sorted(by_mutator.items())}, "crash_cases": crashes[:20],
            "python": platform.python_version(), "numpy": np.__version__}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", type=int, default=100_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--crash-dir", type=Path, default=Path("out/fuzz_gaussian_codec_crashes"))
    args = ap.parse_args()
    r = run(args.cases, args.seed, args.crash_dir)
    print(f"{r['cases']} cases in {r['seconds']:.0f} s (slowest case {r['max_case_seconds'] * 1000:.1f} ms), {r['crashes']} crashes")
    print("| outcome | cases |\n|---|---:|")
    for k, v in r["results"].items():
        print(f"| {k} | {v} |")
    print("\n| mutator | cases | accepted | rejected | crashes |\n|---|---:|---:|---:|---:|")
    for k, v in r["by_mutator"].items():
        rej = sum(c for o, c in v.items() if o.startswith("rejected"))
        print(f"| {k} | {sum(v.values())} | {v.get('accepted', 0)} | {rej} | {v.get('CRASH', 0)} |")
    for c in r["crash_cases"][:5]:
        print(f"CRASH seed {c['seed']} ({c['mutator']}): {c['error']}\n{c['traceback']}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(r, indent=1))
    sys.exit(1 if r["crashes"] else 0)


if __name__ == "__main__":
    main()
