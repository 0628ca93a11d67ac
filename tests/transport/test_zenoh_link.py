"""Zenoh transport on loopback: submaps acked through the real store, resends under loss, byte
counts, pose corrections to the right agent only, key checks, and the connection errors."""

import dataclasses
import importlib.util
import logging
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from cokoslam.errors import TransportError
from cokoslam.server.node import MessageHandler, ServerState
from cokoslam.server.store import SubmapStore
from cokoslam.transport.link_model import LinkModel
from cokoslam.transport.messages import AckMessage, DoneMessage, HeartbeatMessage, PoseCorrectionMessage
from cokoslam.transport.wire import WireError, decode, encode, split_sizes
from cokoslam.transport.zenoh_link import (
    AgentLink,
    ServerLink,
    open_client,
    check_key,
    decode_checked,
    key_expr,
    parse_key,
)


def _load_wire_tests():
    """The submap builder of test_wire.py (one definition of a test submap for all transport tests)."""
    spec = importlib.util.spec_from_file_location("_coko_test_wire_helpers", Path(__file__).with_name("test_wire.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_wire_tests = _load_wire_tests()
RUN = "run-1"


def submap(agent_id=1, submap_id=0, n=50, seed=0, mode="rd"):
    return dataclasses.replace(_wire_tests.submap(mode, n=n, seed=seed), run_id=RUN, agent_id=agent_id, submap_id=submap_id)


def poses(agent_id, s=2):
    return PoseCorrectionMessage(RUN, agent_id, np.arange(s, dtype=np.int64), np.repeat(np.eye(4)[None], s, 0), merged=True)


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


class Server:
    """The real server node's message handler (`cokoslam.server.node.MessageHandler`) on a thread,
    over a ServerLink and a SubmapStore, without the pipeline (new submaps are only recorded).

    `skip_first_ack` leaves the first arrival of every message unacked, forcing the agent to resend
    (so the store sees duplicates). `secret` signs acks and requires signed messages;
    `zenoh_config` is a Zenoh config file for the router (TLS, ACL).
    """

    def __init__(self, endpoint, folder, run_id=RUN, skip_first_ack=False, secret=None, zenoh_config=None, ack_link=None, resend_s=0.3):
        self.link = ServerLink(endpoint, run_id, secret=secret, zenoh_config=zenoh_config, ack_link=ack_link, resend_s=resend_s)
        self.store = SubmapStore(folder, secret=secret)
        self.state = ServerState()
        self.ingested: list = []
        self.puts: list[tuple[str, int, int, bool]] = []  # (kind, agent, submap id or -1, is_new)
        self.heartbeats: list[HeartbeatMessage] = []
        skip = skip_first_ack

        class Handler(MessageHandler):
            def acknowledge(self, msg, is_new):
                if not (skip and is_new):
                    super().acknowledge(msg, is_new)

        self.handler = Handler(self.store, self.link, self.state, self.ingested.append)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    @property
    def rejected(self) -> list[str]:
        return sorted(r for r, n in self.state.rejected.items() for _ in range(n))

    def _loop(self):
        while not self._stop.is_set():
            for key, data in self.link.messages(0.02):
                done = self.handler.handle(key, data)
                if done is None:
                    continue
                if isinstance(done.msg, HeartbeatMessage):
                    self.heartbeats.append(done.msg)
                else:
                    self.puts.append((done.msg.kind, done.msg.agent_id, getattr(done.msg, "submap_id", -1), done.is_new))
            self.link.resend_poses()

    def close(self):
        self._stop.set()
        self._thread.join(5)
        self.link.close()


@pytest.fixture
def endpoint():
    return free_endpoint()


@pytest.fixture
def server(endpoint, tmp_path):
    srv = Server(endpoint, tmp_path / "store")
    yield srv
    srv.close()


def agent(endpoint, agent_id=1, **kwargs):
    kwargs = {"ack_timeout_s": 0.3, "heartbeat_s": 0.1, "connect_timeout_s": 5.0} | kwargs
    return AgentLink(endpoint, RUN, agent_id, **kwargs)


# ----------------------------------------------------------------------------------------------
# key expressions
# ----------------------------------------------------------------------------------------------
def test_key_expressions_round_trip():
    assert key_expr("r", 2, "submap", 7) == "coko/r/agent/2/submap/7"
    assert key_expr("r", 2, "ack") == "coko/r/agent/2/ack"
    for kind in ("done", "heartbeat", "ack", "poses"):
        info = parse_key(key_expr("run-1.a_b", 3, kind))
        assert (info.run_id, info.agent_id, info.kind, info.submap_id) == ("run-1.a_b", 3, kind, None)
    assert parse_key("coko/r/agent/0/submap/12").submap_id == 12


@pytest.mark.parametrize(
    "key",
    ["coko/r/agent/1", "coko/r/agent/x/done", "coko/r/agent/1/submap", "coko/r/agent/1/submap/-1", "coko/r/agent/01/done",
     "coko/r/agent/1/exec", "coko/r/robot/1/done", "other/r/agent/1/done", "coko/r/agent/1/done/more", "coko/*/agent/1/done"],
)
def test_parse_key_rejects(key):
    with pytest.raises(WireError) as err:
        parse_key(key)
    assert err.value.reason == "bad_key"


def test_key_expr_rejects_bad_ids():
    with pytest.raises(TransportError):
        key_expr("a/b", 1, "done")
    with pytest.raises(TransportError):
        key_expr("r*", 1, "done")
    with pytest.raises(ValueError):
        key_expr("r", 1, "submap")
    with pytest.raises(ValueError):
        key_expr("r", 1, "done", 3)
    with pytest.raises(ValueError):
        key_expr("r", -1, "done")


def test_check_key_rejects_mismatch():
    msg = submap(agent_id=1, submap_id=3)
    check_key("coko/run-1/agent/1/submap/3", msg)
    for key in ("coko/run-2/agent/1/submap/3", "coko/run-1/agent/2/submap/3", "coko/run-1/agent/1/submap/4", "coko/run-1/agent/1/done"):
        with pytest.raises(WireError) as err:
            decode_checked(key, encode(msg))
        assert err.value.reason == "key_mismatch"


def test_done_ack_uses_submap_id_minus_one_on_the_wire():
    ack = decode(encode(AckMessage("r", 1, -1, "sha256:" + "1" * 64)))
    assert isinstance(ack, AckMessage) and ack.submap_id == -1


# ----------------------------------------------------------------------------------------------
# loopback
# ----------------------------------------------------------------------------------------------
def test_submap_and_done_acked_and_bytes_counted(server, endpoint):
    msg = submap(agent_id=1, submap_id=0)
    with agent(endpoint, 1, ack_timeout_s=5.0) as link:
        content_hash = link.send_submap(msg)
        assert link.wait_all_acked(5.0) and link.pending() == []
        done = DoneMessage(RUN, 1, n_submaps=1, frames=30)
        link.send_done(done)
        assert link.wait_all_acked(5.0)
        sent = link.bytes.as_dict()
        report = link.bytes_report()
    data = encode(msg)
    framing, payload = split_sizes(data)
    assert sent["submap"] == {"messages": 1, "payload": payload, "framing": framing, "resent": 0, "denied": 0, "bytes": len(data)}
    assert sent["done"]["bytes"] == len(encode(done)) and sent["done"]["messages"] == 1
    assert sent["heartbeat"]["messages"] >= 1
    assert sent["total"] == sum(sent[k]["bytes"] for k in ("submap", "done", "heartbeat"))
    assert sent["messages"] == sum(sent[k]["messages"] for k in ("submap", "done", "heartbeat"))
    assert report["link"] is None and report["submap"] == sent["submap"]
    assert server.store.stored_hash(1, 0) == content_hash == server.store.content_hash(data)
    assert server.store.submap_path(1, 0).read_bytes() == data
    assert server.store.load()[1][1].n_submaps == 1
    deadline = time.monotonic() + 2  # the server counts an ack once its put returns, maybe after the agent has it
    while server.link.bytes["ack"]["messages"] < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert server.link.bytes["ack"]["messages"] == 2
    assert server.heartbeats and all(h.agent_id == 1 for h in server.heartbeats)


def test_two_agents_kept_separate_and_poses_to_the_right_agent(server, endpoint):
    with agent(endpoint, 1) as a1, agent(endpoint, 2) as a2:
        a1.send_submap(submap(agent_id=1, submap_id=0, seed=1))
        a2.send_submap(submap(agent_id=2, submap_id=0, seed=2))
        assert a1.wait_all_acked(5.0) and a2.wait_all_acked(5.0)
        server.link.send_poses(poses(2, s=3))
        got = a2.wait_poses(5.0)
        assert got is not None and got.agent_id == 2 and got.submap_ids.tolist() == [0, 1, 2]
        assert a1.wait_poses(0.3) is None
    submaps, _ = server.store.load()
    assert sorted((m.agent_id, m.submap_id) for m in submaps) == [(1, 0), (2, 0)]
    assert server.store.stored_hash(1, 0) != server.store.stored_hash(2, 0)


def test_loss_recovered_by_resends_and_duplicates_deduplicated(endpoint, tmp_path):
    srv = Server(endpoint, tmp_path / "store", skip_first_ack=True)
    try:
        with agent(endpoint, 1, ack_timeout_s=0.15, link=LinkModel(rate_mbit=10.0, loss=0.5, seed=3)) as link:
            for k in range(5):
                link.send_submap(submap(agent_id=1, submap_id=k, seed=k))
            link.send_done(DoneMessage(RUN, 1, n_submaps=5, frames=100))
            assert link.wait_all_acked(15.0), link.pending()
            model = link.bytes_report()["link"]
            sent = link.bytes.as_dict()
        assert model["dropped"] > 0 and model["attempts"] > 6
        assert sent["submap"]["resent"] > 0 and sent["submap"]["messages"] > 5
        assert model["seconds"] > 0
    finally:
        srv.close()
    news = [p for p in srv.puts if p[3]]
    dups = [p for p in srv.puts if not p[3]]
    assert len(news) == 6 and len(dups) >= 6  # every message arrived at least twice, stored once
    submaps, done = srv.store.load()
    assert [m.submap_id for m in submaps] == [p[2] for p in news if p[0] == "submap"]  # arrival order
    assert done[1].n_submaps == 5


def test_server_restart_resumes_and_acks_resends(endpoint, tmp_path):
    folder = tmp_path / "store"
    srv = Server(endpoint, folder, skip_first_ack=True)  # stores, then "crashes" before acking
    with agent(endpoint, 1, ack_timeout_s=0.2) as link:
        link.send_submap(submap(agent_id=1, submap_id=0))
        deadline = time.monotonic() + 5
        while not srv.puts and time.monotonic() < deadline:
            time.sleep(0.02)
        srv.close()
        assert link.pending() == [("submap", 0)]
        srv = Server(endpoint, folder)  # restarted: the store already holds the submap
        try:
            assert link.wait_all_acked(10.0)
        finally:
            srv.close()
    assert srv.puts and all(not p[3] for p in srv.puts)


def test_wrong_agent_pose_correction_ignored(server, endpoint, caplog):
    with agent(endpoint, 1) as link:
        raw = open_client(endpoint, 5.0)
        try:
            raw.put(key_expr(RUN, 1, "poses"), encode(poses(2)))  # agent 2's poses on agent 1's key
            raw.put(key_expr(RUN, 1, "poses"), b"garbage")
            with caplog.at_level(logging.WARNING, logger="cokoslam.transport"):
                assert link.wait_poses(0.5) is None
                raw.put(key_expr(RUN, 1, "poses"), encode(poses(1)))
                assert link.wait_poses(5.0).agent_id == 1
        finally:
            raw.close()
    assert "key_mismatch" in caplog.text and "truncated" in caplog.text


def test_server_survives_bad_keys_bad_bytes_and_callback_errors(endpoint):
    calls = []

    def callback(key, data):
        calls.append(key)
        if len(calls) == 1:
            raise RuntimeError("boom")

    with ServerLink(endpoint, run_id=None, on_message=callback) as srv:
        raw = open_client(endpoint, 5.0)
        try:
            raw.put("coko/r/agent/1/submap/notanumber", b"x")
            raw.put("coko/r/agent/1/submap/0", b"garbage")
            raw.put("coko/other-run/agent/3/done", encode(DoneMessage("other-run", 3, 0, 0)))
            deadline = time.monotonic() + 5
            while len(calls) < 2 and time.monotonic() < deadline:
                time.sleep(0.02)
        finally:
            raw.close()
        assert calls == ["coko/r/agent/1/submap/0", "coko/other-run/agent/3/done"]
        assert srv.stats["bad_key"] == 1 and srv.stats["callback_errors"] == 1


def test_server_queue_skips_identical_pending_copies(endpoint):
    with ServerLink(endpoint, RUN) as srv:
        raw = open_client(endpoint, 5.0)
        try:
            data = encode(submap())
            key = key_expr(RUN, 1, "submap", 4)
            for _ in range(3):
                raw.put(key, data)
            raw.put(key_expr(RUN, 1, "done"), encode(DoneMessage(RUN, 1, 5, 10)))
            deadline = time.monotonic() + 5
            while srv.stats["received"] < 4 and time.monotonic() < deadline:  # all four arrive before we drain
                time.sleep(0.01)
            items = srv.messages(1.0)
        finally:
            raw.close()
        assert [k for k, _ in items] == [key, key_expr(RUN, 1, "done")] and items[0][1] == data
        assert srv.stats["duplicates_skipped"] == 2
        assert srv.next_message(0.05) is None


def test_connect_to_nobody_raises_transport_error(endpoint):
    t = time.monotonic()
    with pytest.raises(TransportError) as err:
        AgentLink(endpoint, RUN, 1, connect_timeout_s=0.5)
    assert endpoint in str(err.value) and "\n" not in str(err.value)
    assert time.monotonic() - t < 3.0


def test_agent_started_before_the_server_connects_when_it_comes_up(endpoint, tmp_path):
    servers = []
    starter = threading.Timer(0.3, lambda: servers.append(Server(endpoint, tmp_path / "store")))
    starter.start()
    try:
        with agent(endpoint, 1, connect_timeout_s=10.0) as link:
            link.send_submap(submap())
            assert link.wait_all_acked(10.0)
    finally:
        starter.join()
        for srv in servers:
            srv.close()


def test_listen_endpoint_taken_raises_transport_error(endpoint):
    with ServerLink(endpoint):
        with pytest.raises(TransportError) as err:
            ServerLink(endpoint)
    assert endpoint in str(err.value)
    with pytest.raises(TransportError):
        ServerLink("not an endpoint")


def test_agent_rejects_foreign_messages_and_use_after_close(server, endpoint):
    link = agent(endpoint, 1)
    with pytest.raises(ValueError):
        link.send_submap(submap(agent_id=2))
    link.close()
    link.close()  # idempotent
    with pytest.raises(TransportError):
        link.send_submap(submap(agent_id=1))


# ----------------------------------------------------------------------------------------------
# HMAC signatures over the link
# ----------------------------------------------------------------------------------------------
SECRET = b"link-secret-0123456789abcdef"


def _wait_for(predicate, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while not predicate() and time.monotonic() < deadline:
        time.sleep(0.02)
    return predicate()


def test_signed_link_end_to_end(endpoint, tmp_path):
    srv = Server(endpoint, tmp_path / "store", secret=SECRET)
    try:
        with agent(endpoint, 1, secret=SECRET) as link:
            link.send_submap(submap(agent_id=1, submap_id=0))
            link.send_done(DoneMessage(RUN, 1, n_submaps=1, frames=30))
            assert link.wait_all_acked(5.0), link.pending()  # the acks were signed and verified
            srv.link.send_poses(poses(1))
            assert link.wait_poses(5.0).agent_id == 1
        assert _wait_for(lambda: srv.heartbeats) and srv.rejected == []
        stored = srv.store.submap_path(1, 0).read_bytes()
        assert "signature" in _wire_tests.unpack(stored)[0]  # the store keeps the signed bytes
        assert len(SubmapStore(tmp_path / "store", secret=SECRET).load()[0]) == 1
    finally:
        srv.close()


def test_signing_server_rejects_unsigned_and_wrongly_signed_agents(endpoint, tmp_path):
    srv = Server(endpoint, tmp_path / "store", secret=SECRET)
    try:
        with agent(endpoint, 1) as unsigned, agent(endpoint, 2, secret=b"wrong-secret-0123456789abcd") as wrong:
            unsigned.send_submap(submap(agent_id=1, submap_id=0))
            wrong.send_submap(submap(agent_id=2, submap_id=0))
            assert _wait_for(lambda: {"unsigned", "bad_signature"} <= set(srv.rejected))
            assert not unsigned.wait_all_acked(0.5) and not wrong.wait_all_acked(0.1)
        assert srv.puts == [] and len(srv.store) == 0
    finally:
        srv.close()


def test_signing_agent_ignores_unsigned_acks_and_poses(server, endpoint, caplog):
    """`server` has no secret: it accepts the signed submap (ignoring the signature) but its acks
    are unsigned, so an agent that has a secret does not take them. Configure both or neither."""
    with caplog.at_level(logging.WARNING, logger="cokoslam.transport"):
        with agent(endpoint, 1, secret=SECRET) as link:
            link.send_submap(submap(agent_id=1, submap_id=0))
            assert _wait_for(lambda: server.puts)  # stored: a server without a secret ignores signatures
            assert not link.wait_all_acked(0.5)
            server.link.send_poses(poses(1))
            assert link.wait_poses(0.5) is None
    assert "ignoring a bad ack: unsigned" in caplog.text and "ignoring a bad pose correction: unsigned" in caplog.text


# ----------------------------------------------------------------------------------------------
# pose corrections: at least once, applied once per version
# ----------------------------------------------------------------------------------------------
def test_pose_corrections_reach_every_agent_under_30_percent_loss_and_apply_once(endpoint, tmp_path):
    """30 % loss both ways (the server's corrections, the agents' heartbeats that confirm them):
    every agent ends with the latest version, each version is applied at most once, an older
    version sent after a newer one is ignored, and the server stops resending once confirmed."""
    ack_faults = LinkModel(loss=0.3, seed=5)
    srv = Server(endpoint, tmp_path / "store", ack_link=ack_faults, resend_s=0.2)
    agents = [agent(endpoint, a, link=LinkModel(loss=0.3, seed=40 + a)) for a in (1, 2, 3)]
    try:
        for a in (1, 2, 3):
            srv.link.send_poses(dataclasses.replace(poses(a), version=1))
        time.sleep(0.3)
        for a in (1, 2, 3):
            srv.link.send_poses(dataclasses.replace(poses(a, s=3), version=2))
            srv.link.send_poses(dataclasses.replace(poses(a), version=1))  # older, after the newer: ignored
        assert _wait_for(lambda: not srv.link.poses_pending(), timeout_s=30.0), srv.link.poses_pending()
        for link in agents:
            got = []
            while (msg := link.wait_poses(0.2)) is not None:
                got.append(msg.version)
            report = link.poses_report()
            assert link.poses_version == 2 and report["version"] == 2, report
            assert got == [2], got  # the newest, once; a repeat or an older version never comes out again
            assert report["applied"] <= 2 and report["applied"] + report["ignored"] == report["received"], report
    finally:
        for link in agents:
            link.close()
        srv.close()
    sent = srv.link.bytes["poses"]
    assert ack_faults.as_dict()["dropped"] > 0 and sent["resent"] > 0, (ack_faults.as_dict(), sent)
    assert sent["denied"] == 0

