"""Copy a run's stored submaps twice, as sent and re-encoded with the quantized Gaussian codec, so the
server can be replayed on both (benchmarks/bm_server.py) and the merged maps compared on the same
submaps.

Usage:
    .venv/bin/python benchmarks/requantize_store.py runs/demo-2a/store /tmp/codec_store
    .venv/bin/python benchmarks/bm_server.py /tmp/codec_store/float --dataset SCENE --resize 320x240 --stride 1 --json
    .venv/bin/python benchmarks/bm_server.py /tmp/codec_store/quantized --dataset SCENE --resize 320x240 --stride 1 --json
"""

from __future__ import annotations

import sys
from pathlib import Path

from cokoslam.transport.wire import decode, encode


def main() -> int:
    if len(sys.argv) != 3:
        print(__doc__)
        return 2
    src, out = Path(sys.argv[1]), Path(sys.argv[2])
    files = sorted(src.rglob("*.coko"))
    if not files:
        raise SystemExit(f"{src}: no .coko files")
    print("| submap | as stored [B] | quantized [B] | ratio |\n|---|---|---|---|")
    for path in files:
        data = path.read_bytes()
        msg = decode(data)
        quantized = encode(msg, gaussian_codec="quantized") if msg.kind == "submap" else data
        rel = path.relative_to(src)
        for name, payload in (("float", encode(msg, gaussian_codec="float")), ("quantized", quantized)):
            target = out / name / rel
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(payload)
        print(f"| {rel} | {len(data):,} | {len(quantized):,} | {len(quantized) / len(data):.1%} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
