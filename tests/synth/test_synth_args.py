"""Argument checks and reuse of an output folder."""

from __future__ import annotations

import pytest

from cokoslam.synth import SynthSummary, generate_dataset


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(agents=0), "agents"),
        (dict(agents=9), "agents"),
        (dict(frames=1), "frames"),
        (dict(width=16, height=12), "size"),
        (dict(width=320, height=10), "size"),
        (dict(seed=-1), "seed"),
        (dict(workers=0), "workers"),
    ],
)
def test_bad_arguments_raise(tmp_path, kwargs, message):
    with pytest.raises(ValueError, match=message):
        generate_dataset(tmp_path / "out", progress=False, **kwargs)
    assert not (tmp_path / "out").exists()


def test_refuses_a_foreign_non_empty_folder(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not empty"):
        generate_dataset(tmp_path, progress=False)
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="not a folder"):
        generate_dataset(tmp_path / "file", progress=False)


def test_overwrites_its_own_previous_output(tmp_path):
    out = tmp_path / "out"
    first = generate_dataset(out, agents=2, frames=4, width=48, height=36, progress=False)
    assert isinstance(first, SynthSummary) and first.seconds > 0
    assert first.contact_sheet.is_file() and first.topview.is_file() and first.manifest.is_file()
    (out / "README.txt").write_text("kept")  # not ours: left alone
    second = generate_dataset(out, agents=1, frames=3, width=48, height=36, progress=False)
    assert (second.agents, second.frames, second.width, second.height) == (1, 3, 48, 36)
    assert not (out / "agent_1").exists()  # stale agent removed
    assert len(list((out / "agent_0" / "results").iterdir())) == 6
    assert (out / "README.txt").read_text() == "kept"
