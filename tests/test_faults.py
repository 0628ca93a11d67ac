"""Fault injection over real Zenoh on loopback (RELIABILITY.md, "Fault injection over Zenoh").

Each faulted run ends like a clean run of the same config, with nothing lost:
  1. 20 % loss plus duplicated and reordered messages, both ways (agents' messages and server's acks);
  2. an agent process SIGKILLed mid-run and restarted with `coko agent --resume`;
  3. the server process SIGKILLed mid-run and restarted with `coko server --resume`;
  4. the server frozen (SIGSTOP) for longer than Zenoh's lease while the agents keep sending.

The agents are not bit-deterministic (two clean runs give different submaps even with one thread),
so content is compared against the faulted run's own submaps (each stored exactly once, byte for
byte) and the merged result against the clean run within tolerances. Tests 1, 3 and 4 reuse the
submaps of one clean mapping pass (module fixture) and fault only the transport and the server.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from cokoslam.agent.run import run_agent
from cokoslam.config import load_config
from cokoslam.config.loader import dump_config
from cokoslam.datasets import load_dataset
from cokoslam.launch import free_tcp_port
from cokoslam.server.node import run_server
from cokoslam.transport.link_model import LinkModel
from cokoslam.transport.messages import DoneMessage
from cokoslam.transport.wire import encode
from cokoslam.transport.zenoh_link import AgentLink

RUN = "faults"
FAST = ["dataset.resize=null", "merge.refine_min_passes=0", "merge.refine_iterations=20", "transport.ack_timeout_s=1.0",
        "keyframing.mode=every_n", "keyframing.every_n=8", "keyframing.new_submap_every=20",
        "mapping.new_submap_iterations=60", "mapping.iterations=10", "tracking.iterations=10"]


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------
def spawn(args: list[str], log: Path) -> subprocess.Popen:
    """`python -m cokoslam ...` with one thread (the machine is shared), output to `log`."""
    env = dict(os.environ, OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE", PYTHONUNBUFFERED="1")
    with open(log, "ab") as handle:
        return subprocess.Popen([sys.executable, "-m", "cokoslam", *args], stdout=handle, stderr=subprocess.STDOUT, env=env)


def server_args(endpoint: str, out: Path, config: Path, resume: bool = False) -> list[str]:
    return ["server", "--listen", endpoint, "--out", str(out), "--config", str(config), "--expect", "2", "--run-id", RUN, "--quiet",
            *(["--resume"] if resume else [])]


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGCONT)  # a frozen process cannot act on SIGTERM
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def feed(endpoint: str, produced: dict, frames: dict, between=None, links: dict | None = None, ack_timeout_s: float = 1.0,
         requeue_after: bool = False) -> dict:
    """Send each agent's produced submaps over its own AgentLink (one thread per agent): submap 0,
    wait for its ack; then `between()` once (both agents past that point); then the rest and done,
    and wait until everything is acked. `requeue_after` sends submap 0 again at the end (a resend
    of something already stored). Returns {agent: bytes_report}."""
    links = links or {}
    barrier = threading.Barrier(len(produced), action=between)
    reports: dict = {}
    errors: list[str] = []

    def one(agent_id: int) -> None:
        messages = produced[agent_id]
        try:
            with AgentLink(endpoint, RUN, agent_id, ack_timeout_s=ack_timeout_s, link=links.get(agent_id), connect_timeout_s=60) as link:
                link.send_submap(messages[0])
                if not link.wait_all_acked(90):
                    errors.append(f"agent {agent_id}: submap 0 never acknowledged")
                barrier.wait(timeout=120)
                for msg in messages[1:]:
                    link.send_submap(msg)
                link.send_done(DoneMessage(RUN, agent_id, len(messages), frames[agent_id]))
                if requeue_after:
                    link.requeue_submap(encode(messages[0]))
                if not link.wait_all_acked(180):
                    errors.append(f"agent {agent_id}: still unacked after 180 s: {link.pending()}")
                reports[agent_id] = link.bytes_report()
        except Exception as exc:  # noqa: BLE001 - reported below, on the test's thread
            errors.append(f"agent {agent_id}: {exc!r}")

    threads = [threading.Thread(target=one, args=(a,), daemon=True) for a in produced]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=400)
    assert not errors, errors
    return reports


def stored_once(out: Path, expected: dict[int, list[bytes]]) -> None:
    """The store holds exactly the expected submaps, byte for byte, each arrived exactly once, and
    the pipeline registered each exactly once."""
    store = out / "store"
    for agent_id, datas in expected.items():
        names = sorted(p.name for p in (store / f"agent_{agent_id}").glob("submap_*.coko"))
        assert names == [f"submap_{k}.coko" for k in range(len(datas))], (agent_id, names)
        for k, data in enumerate(datas):
            assert (store / f"agent_{agent_id}" / f"submap_{k}.coko").read_bytes() == data, f"agent {agent_id} submap {k} differs"
    arrivals = [json.loads(line) for line in (store / "arrivals.jsonl").read_text().splitlines()]
    pairs = [(r["agent"], r["submap"]) for r in arrivals]
    assert sorted(pairs) == sorted((a, k) for a, d in expected.items() for k in range(len(d))), pairs  # none twice, none missing
    summary = json.loads((out / "server.json").read_text())
    added = summary["transport"]["pipeline_add_submap"]
    assert added == {f"{a}/{k}": 1 for a, d in expected.items() for k in range(len(d))}, added


def same_merge(summary: dict, clean: dict) -> dict:
    """The merged result matches the clean run's: same merged agents, each agent's transform into
    the merged frame within 5 cm / 2 degrees, the map's Gaussian count within 5 %, refinement PSNR
    within 1 dB. Returns the differences (for RELIABILITY.md)."""
    assert summary["merged_agents"] == clean["merged_agents"], (summary["merged_agents"], clean["merged_agents"])
    diffs = {}
    for agent, T in clean["agent_to_merged"].items():
        A, B = np.asarray(T), np.asarray(summary["agent_to_merged"][agent])
        dt = float(np.linalg.norm(A[:3, 3] - B[:3, 3]))
        cos = np.clip((np.trace(A[:3, :3].T @ B[:3, :3]) - 1) / 2, -1, 1)
        diffs[agent] = {"trans_cm": round(100 * dt, 2), "rot_deg": round(float(np.degrees(np.arccos(cos))), 3)}
        assert dt < 0.05 and diffs[agent]["rot_deg"] < 2.0, diffs
    g, g0 = summary["gaussians"]["refined"], clean["gaussians"]["refined"]
    assert abs(g - g0) <= 0.05 * g0, (g, g0)
    psnr, psnr0 = summary["refine"]["target_psnr_after"], clean["refine"]["target_psnr_after"]
    assert abs(psnr - psnr0) < 1.0, (psnr, psnr0)
    return {"pose": diffs, "gaussians": [g0, g], "psnr": [round(psnr0, 2), round(psnr, 2)]}


def record(name: str, doc: dict) -> None:
    """Print the numbers a run produced (pytest -s shows them; RELIABILITY.md quotes them)."""
    print(f"\nFAULTS {name}: {json.dumps(doc)}")


# ----------------------------------------------------------------------------------------------
# fixtures: one clean mapping pass and one clean server run, shared by the tests
# ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def produced(tiny_scene, tmp_path_factory):
    """{agent: [SubmapMessage]} of both agents on the tiny scene, and {agent: frames}."""
    cfg = load_config("synthetic", FAST)
    ds = load_dataset("auto", tiny_scene)
    out = {}
    for agent_id in (0, 1):
        _, _, writer = run_agent(cfg, ds.agents[agent_id], agent_id, tmp_path_factory.mktemp("agents"), RUN, progress=False)
        out[agent_id] = writer.messages
    assert all(len(m) >= 2 for m in out.values())
    return out, {a: len(ds.agents[a]) for a in out}


def serve_in_thread(cfg, endpoint: str, out: Path, ack_link: LinkModel | None = None, expect: int = 2):
    result: dict = {}

    def target() -> None:
        try:
            result["summary"] = run_server(cfg, endpoint, out, expect=expect, run_id=RUN, progress=False, idle_timeout_s=120, ack_link=ack_link)
        except BaseException as exc:  # noqa: BLE001
            result["error"] = exc

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    return thread, result


@pytest.fixture(scope="module")
def clean(produced, tmp_path_factory):
    """The server's summary for the produced submaps over a fault-free link."""
    messages, frames = produced
    cfg = load_config("synthetic", FAST)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    out = tmp_path_factory.mktemp("clean") / "server"
    thread, result = serve_in_thread(cfg, endpoint, out)
    feed(endpoint, messages, frames)
    thread.join(timeout=300)
    assert "summary" in result, result.get("error")
    stored_once(out, {a: [encode(m) for m in ms] for a, ms in messages.items()})
    return result["summary"]


# ----------------------------------------------------------------------------------------------
# 1. loss, duplication, reordering both ways
# ----------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_lossy_duplicating_reordering_link_loses_nothing(produced, clean, tmp_path):
    messages, frames = produced
    cfg = load_config("synthetic", FAST)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    out = tmp_path / "server"
    faults = dict(loss=0.2, duplicate=0.2, reorder=0.2)
    agent_links = {a: LinkModel(seed=10 + a, **faults) for a in messages}
    ack_link = LinkModel(seed=20, **faults)
    t0 = time.monotonic()
    thread, result = serve_in_thread(cfg, endpoint, out, ack_link=ack_link)
    reports = feed(endpoint, messages, frames, links=agent_links, ack_timeout_s=0.5)
    thread.join(timeout=300)
    assert "summary" in result, result.get("error")
    summary = result["summary"]

    stored_once(out, {a: [encode(m) for m in ms] for a, ms in messages.items()})
    diffs = same_merge(summary, clean)
    # The faults really happened, both ways, and were recovered from by resends and dedup.
    agents = [r["link"] for r in reports.values()]
    assert sum(a["dropped"] for a in agents) > 0 and sum(a["duplicated"] for a in agents) > 0 and sum(a["reordered"] for a in agents) > 0
    acks = summary["transport"]["ack_faults"]
    assert acks["dropped"] > 0 and acks["duplicated"] > 0 and acks["reordered"] > 0, acks
    resent = sum(r["submap"]["resent"] + r["done"]["resent"] for r in reports.values())
    dropped_dups = summary["transport"]["duplicates"] + summary["transport"]["link"]["duplicates_skipped"]
    assert resent > 0 and dropped_dups > 0
    record("loss_dup_reorder", {
        "agent_link": {a: {k: r["link"][k] for k in ("attempts", "dropped", "duplicated", "reordered")} for a, r in reports.items()},
        "acks": {k: acks[k] for k in ("attempts", "dropped", "duplicated", "reordered")},
        "resent": resent, "store_duplicates": summary["transport"]["duplicates"],
        "queue_duplicates": summary["transport"]["link"]["duplicates_skipped"], "stored": summary["transport"]["stored_submaps"],
        "loops_accepted": [clean["loops_accepted"], summary["loops_accepted"]], "merge": diffs,
        "seconds": round(time.monotonic() - t0, 1)})


# ----------------------------------------------------------------------------------------------
# 3 and 4. the server killed and restarted with --resume; the server frozen
# ----------------------------------------------------------------------------------------------
def _server_outage(produced, clean, tmp_path: Path, how: str, outage_s: float) -> dict:
    messages, frames = produced
    cfg = load_config("synthetic", FAST)
    config = tmp_path / "config.yaml"
    dump_config(cfg, config)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    out = tmp_path / "server"
    log = tmp_path / "server.log"
    procs = [spawn(server_args(endpoint, out, config), log)]
    events: dict = {}

    def outage() -> None:  # both agents' submap 0 are stored and acked; the rest is sent during the outage
        events["stored_before"] = len((out / "store" / "arrivals.jsonl").read_text().splitlines())
        if how == "kill":
            procs[0].send_signal(signal.SIGKILL)
            procs[0].wait()
            threading.Timer(outage_s, lambda: procs.append(spawn(server_args(endpoint, out, config, resume=True), log))).start()
        else:
            procs[0].send_signal(signal.SIGSTOP)
            threading.Timer(outage_s, lambda: procs[0].send_signal(signal.SIGCONT)).start()
        events["outage_at"] = time.monotonic()

    t0 = time.monotonic()
    try:
        # The kill case also re-sends submap 0 after the restart: the restarted server holds it
        # (from its store) and must neither store nor register it again.
        reports = feed(endpoint, messages, frames, between=outage, requeue_after=(how == "kill"))
        drained_s = time.monotonic() - events["outage_at"]
        assert procs[-1].wait(timeout=300) == 0, log.read_text()[-3000:]
    finally:
        time.sleep(outage_s + 0.5)  # a pending restart timer
        for p in procs:
            stop(p)
    summary = json.loads((out / "server.json").read_text())
    stored_once(out, {a: [encode(m) for m in ms] for a, ms in messages.items()})
    diffs = same_merge(summary, clean)
    resent = sum(r["submap"]["resent"] + r["done"]["resent"] for r in reports.values())
    assert resent > 0  # the outage was real: what was sent into it had to be resent
    return {"stored_before_outage": events["stored_before"], "resent": resent, "store_duplicates": summary["transport"]["duplicates"],
            "resumed_submaps": summary["transport"]["resumed_submaps"], "stored": summary["transport"]["stored_submaps"],
            "drained_s_after_outage_start": round(drained_s, 1), "loops_accepted": [clean["loops_accepted"], summary["loops_accepted"]],
            "merge": diffs, "seconds": round(time.monotonic() - t0, 1)}


@pytest.mark.slow
def test_server_killed_and_resumed_loses_nothing_and_registers_each_submap_once(produced, clean, tmp_path):
    numbers = _server_outage(produced, clean, tmp_path, "kill", outage_s=3.0)
    assert numbers["stored_before_outage"] == 2 and numbers["resumed_submaps"] == 2, numbers
    assert numbers["store_duplicates"] >= 2, numbers  # the re-sent submap 0 of each agent, deduplicated
    record("server_kill_resume", numbers)


@pytest.mark.slow
def test_server_frozen_longer_than_the_zenoh_lease_then_outboxes_drain(produced, clean, tmp_path):
    numbers = _server_outage(produced, clean, tmp_path, "stop", outage_s=12.0)
    assert numbers["drained_s_after_outage_start"] >= 12.0, numbers
    record("server_frozen", numbers)


# ----------------------------------------------------------------------------------------------
# 2. an agent process killed and restarted with --resume
# ----------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_agent_killed_and_resumed_from_its_checkpoint(tiny_scene, clean, tmp_path):
    cfg = load_config("synthetic", FAST + [f"dataset.path={tiny_scene}"])
    config = tmp_path / "config.yaml"
    dump_config(cfg, config)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    run = tmp_path / "run"
    logs = {name: tmp_path / f"{name}.log" for name in ("server", "agent_0", "agent_1")}

    def agent_args(agent_id: int, resume: bool = False) -> list[str]:
        return ["agent", "--connect", endpoint, "--config", str(config), "--agent", str(agent_id), "--out", str(run),
                "--run-id", RUN, "--quiet", *(["--resume"] if resume else [])]

    t0 = time.monotonic()
    server = spawn(server_args(endpoint, run, config), logs["server"])
    agents = [spawn(agent_args(a), logs[f"agent_{a}"]) for a in (0, 1)]
    procs = [server, *agents]
    checkpoint = run / "agent_0" / "checkpoint.json"
    status = run / "agent_0" / "status.json"
    try:
        # Freeze the server shortly before agent 0 finishes its first submap, so that submap is
        # unacknowledged when agent 0 is killed right after its checkpoint (mid-run: frames 20-39 remain).
        frozen = False
        while not checkpoint.exists():
            assert agents[0].poll() is None, logs["agent_0"].read_text()[-3000:]
            assert time.monotonic() - t0 < 240, "agent 0 never wrote a checkpoint"
            if not frozen and status.exists() and json.loads(status.read_text() or "{}").get("frame", 0) >= 17:
                server.send_signal(signal.SIGSTOP)
                frozen = True
            time.sleep(0.05)
        agents[0].send_signal(signal.SIGKILL)
        agents[0].wait()
        server.send_signal(signal.SIGCONT)
        killed = json.loads(checkpoint.read_text())
        acked_at_kill = (run / "agent_0" / "acked.jsonl").read_text().count("\n") if (run / "agent_0" / "acked.jsonl").exists() else 0
        assert killed["first_frame"] < killed["frames"] and killed["next_submap_id"] >= 1, killed
        resumed = spawn(agent_args(0, resume=True), logs["agent_0"])
        procs.append(resumed)
        for p, name in ((resumed, "agent_0"), (agents[1], "agent_1"), (server, "server")):
            assert p.wait(timeout=400) == 0, f"{name} failed:\n{logs[name].read_text()[-3000:]}"
    finally:
        for p in procs:
            stop(p)
    agent_log = logs["agent_0"].read_text()
    assert f"resuming at frame {killed['first_frame']}" in agent_log, agent_log[-3000:]
    assert frozen and acked_at_kill == 0, (frozen, acked_at_kill)  # the kill really left submap 0 unacknowledged...
    assert "re-sending the 1 unacknowledged: [0]" in agent_log, agent_log[-3000:]  # ...and the restart re-sent it
    # Every submap the agents produced (their own copies) is in the store exactly once, byte for byte.
    expected = {}
    for a in (0, 1):
        files = sorted((run / f"agent_{a}" / "submaps").glob("submap_*.coko"))
        expected[a] = [p.read_bytes() for p in files]
    stored_once(run, expected)
    summary = json.loads((run / "server.json").read_text())
    diffs = same_merge(summary, clean)
    trajectory = (run / "agent_0" / "trajectory.tum").read_text().splitlines()
    assert len(trajectory) == killed["frames"]  # restored poses before the checkpoint, re-tracked after it
    bytes0 = json.loads((run / "agent_0" / "bytes.json").read_text())
    record("agent_kill_resume", {
        "killed_at": {"first_frame": killed["first_frame"], "next_submap_id": killed["next_submap_id"], "acks_recorded": acked_at_kill},
        "requeued_log": [line for line in agent_log.splitlines() if "re-sending" in line][-1:],
        "agent0_submap_messages_after_restart": bytes0["submap"]["messages"], "store_duplicates": summary["transport"]["duplicates"],
        "stored": summary["transport"]["stored_submaps"], "loops_accepted": [clean["loops_accepted"], summary["loops_accepted"]],
        "merge": diffs, "seconds": round(time.monotonic() - t0, 1)})


# ----------------------------------------------------------------------------------------------
# the pieces, fast
# ----------------------------------------------------------------------------------------------
def test_route_duplicates_holds_back_and_flushes_in_order():
    dup = LinkModel(duplicate=0.999999)
    assert dup.route("a", 1) == ["a", "a"] and dup.as_dict()["duplicated"] == 1
    held = LinkModel(reorder=0.999999)
    assert held.route("a", 1) == []  # held back...
    assert held.route("b", 1) == ["b", "a"]  # ...and put right after the next message
    assert held.route("c", 1) == [] and held.flush() == ["c"] and held.flush() == []
    lossy = LinkModel(loss=0.5, duplicate=0.3, reorder=0.3, seed=3)
    sent = [x for i in range(2000) for x in lossy.route(i, 1)] + lossy.flush()
    d = lossy.as_dict()
    assert len(set(sent)) == d["attempts"] - d["dropped"]  # only losses lose anything
    assert 800 < d["dropped"] < 1200 and d["duplicated"] > 0 and d["reordered"] > 0
    assert sent != sorted(sent)
    with pytest.raises(ValueError, match="duplicate"):
        LinkModel(duplicate=1.0)


def test_checkpoint_round_trip_and_refusals(tmp_path):
    from cokoslam.agent.agent import FrameRecord
    from cokoslam.agent.checkpoint import Checkpoint, CheckpointError, load_checkpoint, save_checkpoint

    poses = np.stack([np.eye(4) + 1e-3 * np.random.default_rng(k).standard_normal((4, 4)) for k in range(3)])
    records = [FrameRecord(k, poses[k], "keyframe" if k else "new_submap", 0, "origin", float("nan"), 0.125 * k) for k in range(3)]
    ckpt = Checkpoint(RUN, 1, 40, 3, 1, records, poses[2] + 1.0)
    save_checkpoint(tmp_path, ckpt)
    back = load_checkpoint(tmp_path, RUN, 1, 40)
    assert np.array_equal(back.poses, poses) and np.array_equal(back.anchor_pose, poses[2] + 1.0)  # exact, not approximate
    assert back.records[2].distance_to_anchor == 0.25 and np.isnan(back.records[0].distance_to_keyframes)
    assert (back.first_frame, back.next_submap_id, back.finished) == (3, 1, False)
    assert load_checkpoint(tmp_path / "nowhere", RUN, 1, 40) is None
    with pytest.raises(CheckpointError, match="not of run"):
        load_checkpoint(tmp_path, RUN, 0, 40)
    (tmp_path / "checkpoint.json").write_text('{"schema": 1, "run_id": ')
    with pytest.raises(CheckpointError, match="unreadable"):
        load_checkpoint(tmp_path, RUN, 1, 40)


def _small_submap(submap_id: int):
    """A small valid submap of agent 0 (the builder of tests/transport/test_wire.py)."""
    import dataclasses
    import importlib.util

    path = Path(__file__).resolve().parent / "transport" / "test_wire.py"
    spec = importlib.util.spec_from_file_location("_coko_test_wire_helpers", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return dataclasses.replace(module.submap("rd", n=30, seed=submap_id), run_id=RUN, agent_id=0, submap_id=submap_id)


def test_ack_log_survives_a_cut_line_and_requeue_skips_acked(tmp_path):
    from cokoslam.agent.checkpoint import AckLog, Checkpoint
    from cokoslam.agent.node import requeue_unacked
    from cokoslam.transport.keys import message_hash

    folder = tmp_path / "agent_0"
    (folder / "submaps").mkdir(parents=True)
    datas = [encode(_small_submap(k)) for k in range(3)]
    for k, data in enumerate(datas):
        (folder / "submaps" / f"submap_{k:04d}.coko").write_bytes(data)
    log = AckLog(folder / "acked.jsonl")
    log.record("submap", 0, message_hash(datas[0]))
    with open(folder / "acked.jsonl", "a") as f:
        f.write('{"kind":"submap","sub')  # a crash mid-line
    assert log.acked() == {("submap", 0, message_hash(datas[0]))}

    class Outbox:
        def __init__(self):
            self.sent = []

        def requeue_submap(self, data):
            self.sent.append(data)

    outbox = Outbox()
    n = len(datas)
    ckpt = Checkpoint(RUN, 0, 40, 20, n, [], np.eye(4))  # only the submap count matters here
    assert requeue_unacked(outbox, folder, ckpt, log.acked()) == list(range(1, n))
    assert outbox.sent == datas[1:]
    # An ack naming another version does not count: that submap is re-sent.
    assert requeue_unacked(Outbox(), folder, ckpt, {("submap", 0, "sha256:other")}) == list(range(n))


# ----------------------------------------------------------------------------------------------
# 2b. HMAC signing: an agent killed and resumed re-sends its stored copies, signed
# ----------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_signed_agent_killed_and_resumed_resends_signed_copies_the_server_accepts(tiny_scene, tmp_path, monkeypatch):
    """With an HMAC secret, agent 0 is killed after its first submap while no server acknowledges
    (a bare router that only listens), then resumed against the real, signing server: the stored
    copy it re-sends is the exact bytes it sent before the kill (each submap encoded once), signed,
    and the server stores it; nothing is rejected as unsigned."""
    from cokoslam.transport.frame import parse_header
    from cokoslam.transport.server_link import ServerLink
    from cokoslam.transport.wire import SECRET_ENV

    secret = "resume-test-secret-0123456789"
    monkeypatch.setenv(SECRET_ENV, secret)  # the server thread and both agent processes
    cfg = load_config("synthetic", FAST + [f"dataset.path={tiny_scene}", "dataset.frame_limit=16", "keyframing.new_submap_every=8",
                                           "keyframing.every_n=4", "transport.done_timeout_s=30", "transport.poses_timeout_s=60"])
    config = tmp_path / "config.yaml"
    dump_config(cfg, config)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    run = tmp_path / "run"
    log = tmp_path / "agent_0.log"
    args = ["agent", "--connect", endpoint, "--config", str(config), "--agent", "0", "--out", str(run), "--run-id", RUN, "--quiet"]
    t0 = time.monotonic()
    heard: list[tuple[str, bytes]] = []
    checkpoint = run / "agent_0" / "checkpoint.json"
    with ServerLink(endpoint, RUN, on_message=lambda key, data: heard.append((key, data))):  # listens, never acks
        agent = spawn(args, log)
        try:
            # Kill once the submap is both checkpointed and heard: the publish is asynchronous, so
            # a kill right after the checkpoint can lose it in flight (CI saw nothing heard once).
            while not (checkpoint.exists() and any(key.endswith("/submap/0") for key, _ in list(heard))):
                assert agent.poll() is None, log.read_text()[-3000:]
                assert time.monotonic() - t0 < 120, "agent 0 never wrote a checkpoint and sent its first submap"
                time.sleep(0.05)
            agent.send_signal(signal.SIGKILL)
            agent.wait()
        finally:
            stop(agent)
    local = (run / "agent_0" / "submaps" / "submap_0000.coko").read_bytes()
    assert parse_header(local)[0].get("signature"), "the run folder copy is not signed"
    sent = {data for key, data in heard if key.endswith("/submap/0")}
    assert sent == {local}, "what went on the wire is not the stored copy (encoded twice?)"

    thread, result = serve_in_thread(cfg, endpoint, run, expect=1)
    resumed = spawn(args + ["--resume"], log)
    try:
        assert resumed.wait(timeout=240) == 0, log.read_text()[-3000:]
    finally:
        stop(resumed)
    thread.join(timeout=120)
    assert "summary" in result, result.get("error")
    transport = result["summary"]["transport"]
    assert transport["signed"] and transport["rejected"] == {}, transport["rejected"]
    assert "re-sending the 1 unacknowledged: [0]" in log.read_text()
    stored_once(run, {0: [p.read_bytes() for p in sorted((run / "agent_0" / "submaps").glob("submap_*.coko"))]})
    assert (run / "store" / "agent_0" / "submap_0.coko").read_bytes() == local
    assert transport["poses"]["confirmed"] == [0], transport["poses"]
    record("signed_agent_kill_resume", {"seconds": round(time.monotonic() - t0, 1), "poses": transport["poses"]})

