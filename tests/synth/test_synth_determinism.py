"""Same seed: byte-identical files (whatever the number of worker processes); other seed: different."""

from __future__ import annotations

from pathlib import Path

from cokoslam.synth import generate_dataset


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_same_bytes_other_seed_differs(tmp_path):
    kwargs = dict(agents=2, frames=5, width=64, height=48, progress=False)
    a = _files(generate_dataset(tmp_path / "a", seed=0, workers=1, **kwargs).out_dir)
    b = _files(generate_dataset(tmp_path / "b", seed=0, workers=2, **kwargs).out_dir)
    c = _files(generate_dataset(tmp_path / "c", seed=1, workers=1, **kwargs).out_dir)
    assert len(a) == 2 * (1 + 2 * 5) + 3
    assert a.keys() == b.keys() == c.keys()
    assert a == b
    for name in ("agent_0/results/frame000000.jpg", "agent_0/results/depth000000.png", "agent_1/traj.txt",
                 "manifest.json"):
        assert a[name] != c[name], name
