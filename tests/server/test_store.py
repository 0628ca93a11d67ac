"""Submap store: exact bytes written atomically, dedup by (agent, submap, hash), hostile input
rejected with nothing written, and resume (arrival order, corrupt files skipped with a warning)."""

import dataclasses
import importlib.util
import json
import logging
import struct
from pathlib import Path

import numpy as np
import pytest

from cokoslam.server.store import SubmapStore
from cokoslam.transport.messages import AckMessage, DoneMessage, HeartbeatMessage, SubmapMessage
from cokoslam.transport.wire import WireError, WireLimits, encode


def _load_wire_tests():
    """The submap builder and tampering helpers of tests/transport/test_wire.py."""
    path = Path(__file__).resolve().parents[1] / "transport" / "test_wire.py"
    spec = importlib.util.spec_from_file_location("_coko_test_wire_helpers", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_wire_tests = _load_wire_tests()
RUN = "run-1"


def submap(agent_id=1, submap_id=0, seed=0, n=50, mode="rd") -> SubmapMessage:
    return dataclasses.replace(_wire_tests.submap(mode, n=n, seed=seed), run_id=RUN, agent_id=agent_id, submap_id=submap_id)


def files(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())


def same(a: SubmapMessage, b: SubmapMessage) -> bool:
    return (a.agent_id, a.submap_id, a.mode) == (b.agent_id, b.submap_id, b.mode) and all(
        np.array_equal(a.gaussians[k], b.gaussians[k]) for k in a.gaussians
    ) and np.array_equal(a.keyframe_poses, b.keyframe_poses)


def test_put_writes_exact_bytes_and_an_arrival_line(tmp_path):
    store = SubmapStore(tmp_path)
    data = encode(submap(agent_id=2, submap_id=5, mode="cd"))
    msg, is_new = store.put(data)
    assert is_new and isinstance(msg, SubmapMessage) and msg.mode == "cd"
    assert (tmp_path / "agent_2" / "submap_5.coko").read_bytes() == data
    (line,) = (tmp_path / "arrivals.jsonl").read_text().splitlines()
    rec = json.loads(line)
    assert (rec["agent"], rec["submap"], rec["bytes"]) == (2, 5, len(data)) and rec["hash"].startswith("sha256:") and rec["time"] > 0
    assert store.stored_hash(2, 5) == rec["hash"] == store.content_hash(data) and store.stored_hash(2, 6) is None
    assert store.ack_for(msg) == AckMessage(RUN, 2, 5, rec["hash"])
    assert files(tmp_path) == ["agent_2/submap_5.coko", "arrivals.jsonl"]  # no temp file left behind


def test_dedup_same_triple_and_keep_first_version(tmp_path, caplog):
    store = SubmapStore(tmp_path)
    first = encode(submap(seed=0))
    store.put(first)
    before = (tmp_path / "arrivals.jsonl").read_bytes()
    msg, is_new = store.put(first)
    assert not is_new and msg.submap_id == 0
    with caplog.at_level(logging.WARNING, logger="cokoslam.server.store"):
        kept, is_new = store.put(encode(submap(seed=9)))  # same (agent, submap), other content
    assert not is_new and same(kept, submap(seed=0))
    assert "different content hash" in caplog.text
    assert (tmp_path / "arrivals.jsonl").read_bytes() == before
    assert (tmp_path / "agent_1" / "submap_0.coko").read_bytes() == first
    assert len(store) == 1


def test_done_written_once_and_acked_with_minus_one(tmp_path):
    store = SubmapStore(tmp_path)
    done = DoneMessage(RUN, 3, n_submaps=4, frames=120)
    msg, is_new = store.put(encode(done))
    assert is_new and msg == done
    assert json.loads((tmp_path / "agent_3" / "done.json").read_text())["n_submaps"] == 4
    assert store.put(encode(done)) == (done, False)
    kept, is_new = store.put(encode(DoneMessage(RUN, 3, n_submaps=5, frames=120)))
    assert kept == done and not is_new
    ack = store.ack_for(done)
    assert ack.submap_id == -1 and ack.content_hash == store.stored_hash(3, -1) == store.content_hash(encode(done))


def _huge_count() -> bytes:
    header, payload = _wire_tests.unpack(encode(submap()))
    (n,) = struct.unpack_from("<Q", payload, 0)
    st = json.loads(payload[8 : 8 + n])
    st["gaussians.means"]["shape"] = [2**40, 3]
    h = json.dumps(st).encode()
    return _wire_tests.reframe(header, struct.pack("<Q", len(h)) + h + payload[8 + n :])


def _nan() -> bytes:
    def mutate(t):
        t["gaussians.means"][0, 0] = np.nan

    return _wire_tests.tampered_tensors(mutate)


@pytest.mark.parametrize(
    "make, reasons",
    [
        (lambda: encode(submap())[:-100], {"truncated"}),
        (lambda: encode(submap())[:6], {"truncated"}),
        (lambda: b"JUNK" + encode(submap())[4:], {"bad_frame"}),
        (_nan, {"non_finite"}),
        (_huge_count, {"bad_payload", "bad_shape"}),
        (lambda: b"", {"truncated"}),
    ],
)
def test_malformed_input_rejected_and_nothing_written(tmp_path, make, reasons):
    store = SubmapStore(tmp_path)
    with pytest.raises(WireError) as err:
        store.put(make())
    assert err.value.reason in reasons
    assert files(tmp_path) == [] and len(store) == 0


def test_too_many_gaussians_for_the_limits(tmp_path):
    store = SubmapStore(tmp_path, limits=WireLimits(max_gaussians=10))
    with pytest.raises(WireError) as err:
        store.put(encode(submap(n=50)))
    assert err.value.reason == "too_large" and files(tmp_path) == []


def test_key_mismatch_rejected_and_heartbeats_not_stored(tmp_path):
    store = SubmapStore(tmp_path)
    data = encode(submap(agent_id=1, submap_id=0))
    with pytest.raises(WireError) as err:
        store.put(data, key="coko/run-1/agent/2/submap/0")
    assert err.value.reason == "key_mismatch"
    beat = HeartbeatMessage(RUN, 1, 0)
    assert store.put(encode(beat), key="coko/run-1/agent/1/heartbeat") == (beat, False)
    assert files(tmp_path) == []
    assert store.put(data, key="coko/run-1/agent/1/submap/0")[1]


def test_resume_in_arrival_order_and_dedup_survives(tmp_path):
    store = SubmapStore(tmp_path)
    order = [(2, 0), (1, 0), (2, 1), (1, 1), (1, 2)]
    sent = {pair: submap(*pair, seed=i) for i, pair in enumerate(order)}
    for pair in order:
        store.put(encode(sent[pair]))
    store.put(encode(DoneMessage(RUN, 1, 3, 90)))

    reopened = SubmapStore(tmp_path)
    submaps, done = reopened.load()
    assert [(m.agent_id, m.submap_id) for m in submaps] == order
    assert all(same(m, sent[(m.agent_id, m.submap_id)]) for m in submaps)
    assert list(done) == [1] and done[1].n_submaps == 3
    assert reopened.put(encode(sent[(1, 1)]))[1] is False
    assert not reopened.put(encode(DoneMessage(RUN, 1, 3, 90)))[1]
    # a fresh store (no load) already knows what it holds, so a restarted server acks resends
    assert SubmapStore(tmp_path).stored_hash(2, 1) == store.stored_hash(2, 1)


def test_corrupt_files_skipped_with_a_warning_and_replaceable(tmp_path, caplog):
    store = SubmapStore(tmp_path)
    for k in range(3):
        store.put(encode(submap(submap_id=k, seed=k)))
    store.put(encode(DoneMessage(RUN, 1, 3, 90)))
    bad = tmp_path / "agent_1" / "submap_1.coko"
    bad.write_bytes(bad.read_bytes()[:-40])  # truncated on disk
    (tmp_path / "agent_1" / "done.json").write_text("{not json")

    with caplog.at_level(logging.WARNING, logger="cokoslam.server.store"):
        reopened = SubmapStore(tmp_path)
        submaps, done = reopened.load()
    assert [m.submap_id for m in submaps] == [0, 2] and done == {}
    assert str(bad) in caplog.text and "done.json" in caplog.text
    # the agent's resend replaces the bad file
    msg, is_new = reopened.put(encode(submap(submap_id=1, seed=1)))
    assert is_new
    assert [m.submap_id for m in SubmapStore(tmp_path).load()[0]] == [0, 1, 2]


def test_orphan_file_and_cut_arrival_line_survive_a_crash(tmp_path, caplog):
    store = SubmapStore(tmp_path)
    store.put(encode(submap(submap_id=0)))
    store.put(encode(submap(submap_id=1, seed=1)))
    arrivals = tmp_path / "arrivals.jsonl"
    lines = arrivals.read_text().splitlines()
    arrivals.write_text(lines[0] + "\n" + lines[1][:15])  # the crash cut the second line
    (tmp_path / "agent_1" / ".submap_2.coko.tmp").write_bytes(b"half a file")

    with caplog.at_level(logging.WARNING, logger="cokoslam.server.store"):
        reopened = SubmapStore(tmp_path)
        assert [m.submap_id for m in reopened.load()[0]] == [0, 1]  # submap 1 is an orphan, placed last
    assert "line 2" in caplog.text
    assert not (tmp_path / "agent_1" / ".submap_2.coko.tmp").exists()
    reopened.put(encode(submap(submap_id=3, seed=3)))
    assert [m.submap_id for m in SubmapStore(tmp_path).load()[0]] == [0, 3, 1]
    assert json.loads(arrivals.read_text().splitlines()[-1])["submap"] == 3


def test_misnamed_file_is_skipped(tmp_path, caplog):
    store = SubmapStore(tmp_path)
    store.put(encode(submap(submap_id=0)))
    (tmp_path / "agent_1" / "submap_0.coko").rename(tmp_path / "agent_1" / "submap_7.coko")
    with caplog.at_level(logging.WARNING, logger="cokoslam.server.store"):
        assert SubmapStore(tmp_path).load()[0] == []
    assert "submap_7.coko" in caplog.text


# ----------------------------------------------------------------------------------------------
# durability and corrupt files on resume
# ----------------------------------------------------------------------------------------------
def test_put_writes_through_a_synced_temp_file_and_a_synced_rename(tmp_path, monkeypatch):
    """The order that makes a crash leave the old state or the new one: write a temp file, fsync
    it, rename it over the final name, fsync the folder; only then append the arrival line."""
    import os

    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        target = os.readlink(f"/proc/self/fd/{fd}")
        events.append(("fsync", Path(target).name if not Path(target).is_dir() else "dir:" + Path(target).name))
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", lambda a, b: events.append(("rename", Path(a).name, Path(b).name)) or real_replace(a, b))
    store = SubmapStore(tmp_path / "store")
    store.put(encode(submap(agent_id=1, submap_id=2)))
    assert events == [
        ("fsync", "dir:store"),  # the new agent_1/ folder's own entry
        ("fsync", ".submap_2.coko.tmp"),
        ("rename", ".submap_2.coko.tmp", "submap_2.coko"),
        ("fsync", "dir:agent_1"),
        ("fsync", "arrivals.jsonl"),
        ("fsync", "dir:store"),  # arrivals.jsonl was created
    ]
    events.clear()
    store.put(encode(submap(agent_id=1, submap_id=3, seed=3)))
    assert events == [("fsync", ".submap_3.coko.tmp"), ("rename", ".submap_3.coko.tmp", "submap_3.coko"), ("fsync", "dir:agent_1"),
                      ("fsync", "arrivals.jsonl")]


def _corrupt_three(folder: Path) -> dict[str, Path]:
    """Four stored submaps of agent 1, three of them then damaged on disk in different ways."""
    store = SubmapStore(folder)
    for k in range(4):
        store.put(encode(submap(submap_id=k, seed=k)))
    paths = {k: store.submap_path(1, k) for k in range(4)}
    truncated, flipped, misnamed = paths[1], paths[2], paths[3]
    truncated.write_bytes(truncated.read_bytes()[:-40])
    data = bytearray(flipped.read_bytes())
    data[-7] ^= 0x10  # one bit of a tensor: the content hash no longer matches
    flipped.write_bytes(bytes(data))
    misnamed.write_bytes(paths[0].read_bytes())  # submap 0's bytes under submap 3's name
    return {"truncated": truncated, "bad_hash": flipped, "name_mismatch": misnamed}


def test_resume_reports_truncated_flipped_and_misnamed_files_and_keeps_them(tmp_path, caplog):
    damaged = _corrupt_three(tmp_path)
    before = {p: p.read_bytes() for p in damaged.values()}
    with caplog.at_level(logging.WARNING, logger="cokoslam.server.store"):
        reopened = SubmapStore(tmp_path)
        submaps, _ = reopened.load()
    assert [m.submap_id for m in submaps] == [0]  # nothing damaged is used
    assert {c.reason: c.path for c in reopened.corrupt} == damaged
    for reason, path in damaged.items():
        assert f"{path} ({reason})" in caplog.text
        assert path.read_bytes() == before[path]  # reported, not deleted or rewritten
    # the agents' resends replace them; the bad copies stay beside them for inspection
    for k in (1, 2, 3):
        assert reopened.put(encode(submap(submap_id=k, seed=k)))[1]
    assert [m.submap_id for m in SubmapStore(tmp_path).load()[0]] == [0, 1, 2, 3]
    for path in damaged.values():
        assert path.with_name(path.name + ".corrupt").read_bytes() == before[path]


def test_opening_a_store_reports_what_it_cannot_index(tmp_path):
    damaged = _corrupt_three(tmp_path)
    opened = SubmapStore(tmp_path)
    # opening checks frames and hashes (not the tensors): the misnamed file is caught by its header
    assert {c.reason for c in opened.corrupt} == {"truncated", "bad_hash", "name_mismatch"}
    assert opened.stored_hash(1, 0) is not None and all(opened.stored_hash(1, k) is None for k in (1, 2, 3))
    assert all(p.exists() for p in damaged.values())


# ----------------------------------------------------------------------------------------------
# signed stores
# ----------------------------------------------------------------------------------------------
SECRET = b"store-secret-0123456789abcdef"


def test_signed_store_keeps_signatures_and_reverifies_on_resume(tmp_path):
    store = SubmapStore(tmp_path, secret=SECRET)
    data = encode(submap(submap_id=0), secret=SECRET)
    assert store.put(data)[1] and store.submap_path(1, 0).read_bytes() == data
    store.put(encode(DoneMessage(RUN, 1, 1, 30), secret=SECRET))
    assert json.loads(store.done_path(1).read_text())["signature"]
    submaps, done = SubmapStore(tmp_path, secret=SECRET).load()
    assert len(submaps) == 1 and done[1].n_submaps == 1
    with pytest.raises(WireError) as err:
        store.put(encode(submap(submap_id=1)))  # unsigned
    assert err.value.reason == "unsigned"


def test_resume_with_another_secret_reports_every_file(tmp_path):
    store = SubmapStore(tmp_path, secret=SECRET)
    store.put(encode(submap(submap_id=0), secret=SECRET))
    store.put(encode(DoneMessage(RUN, 1, 1, 30), secret=SECRET))
    other = SubmapStore(tmp_path, secret=b"not-the-same-secret-01234567")
    assert other.load() == ([], {})
    assert sorted((c.path.name, c.reason) for c in other.corrupt) == [("done.json", "bad_signature"), ("submap_0.coko", "bad_signature")]


def test_resume_with_a_secret_reports_unsigned_files(tmp_path):
    plain = SubmapStore(tmp_path)  # a server that ran without a secret
    plain.put(encode(submap(submap_id=0)))
    plain.put(encode(DoneMessage(RUN, 1, 1, 30)))
    signed = SubmapStore(tmp_path, secret=SECRET)
    assert signed.load() == ([], {})
    assert sorted(c.reason for c in signed.corrupt) == ["unsigned", "unsigned"]


def test_store_without_a_secret_accepts_signed_messages(tmp_path):
    store = SubmapStore(tmp_path)
    msg, is_new = store.put(encode(submap(submap_id=0), secret=SECRET))
    assert is_new and msg.submap_id == 0 and len(store.load()[0]) == 1
