"""The server node over real Zenoh on loopback: malformed messages are rejected (each with its
reason) while a valid two-agent run still completes, merges what it can and answers the agents."""

import json
import os
import struct
import threading
import time

import numpy as np
import pytest
import torch
import zenoh
from safetensors.numpy import load as st_load
from safetensors.numpy import save as st_save

from cokoslam.agent.run import run_agent
from cokoslam.config import load_config
from cokoslam.datasets import load_dataset
from cokoslam.launch import free_tcp_port
from cokoslam.server.node import run_server
from cokoslam.threads import omp_threads, open3d, set_open3d_threads
from cokoslam.transport.messages import DoneMessage
from cokoslam.transport import wire
from cokoslam.transport.wire import encode
from cokoslam.transport.zenoh_link import AgentLink, key_expr

RUN = "robust"


def _raw_client(endpoint: str) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/timeout_ms", "10000")
    return zenoh.open(conf)


def _unpack(data: bytes) -> tuple[dict, bytes]:
    _, _, n = struct.unpack_from("<4sBI", data, 0)
    return json.loads(data[9 : 9 + n]), data[9 + n :]


def _frame(header: dict, payload: bytes) -> bytes:
    """Re-frame with a correct hash, as an attacker who knows the format would."""
    header = dict(header, payload_bytes=len(payload), content_hash=wire.content_hash(header["meta"], payload))
    h = json.dumps(header).encode()
    return struct.pack("<4sBI", b"COKO", 1, len(h)) + h + payload


def _malformed(valid: bytes) -> dict[str, bytes]:
    """Hostile variants of a valid encoded submap, by what is wrong with them."""
    header, payload = _unpack(valid)
    tensors = dict(st_load(payload))

    def with_tensors(**changes) -> bytes:
        return _frame(header, st_save({**tensors, **changes}))

    nan_means = tensors["gaussians.means"].copy()
    nan_means[0, 0] = np.nan
    st_len = int.from_bytes(payload[:8], "little")
    st_header = json.loads(payload[8 : 8 + st_len])
    st_header["gaussians.means"]["shape"] = [10**12, 3]
    huge = json.dumps(st_header).encode()
    return {
        "truncated": valid[: len(valid) // 2],
        "garbage": b"not a coko message at all",
        "wrong_schema": _frame(dict(header, schema=999), payload),
        "huge_count": _frame(header, len(huge).to_bytes(8, "little") + huge + payload[8 + st_len :]),
        "nan": with_tensors(**{"gaussians.means": nan_means}),
        "wrong_dtype": with_tensors(**{"gaussians.means": tensors["gaussians.means"].astype(np.float64)}),
    }


FAST = ["dataset.resize=null", "merge.refine_min_passes=0", "merge.refine_iterations=20", "transport.ack_timeout_s=1.0",
        "keyframing.mode=every_n", "keyframing.every_n=8", "keyframing.new_submap_every=20",
        "mapping.new_submap_iterations=60", "mapping.iterations=10", "tracking.iterations=10"]


@pytest.fixture(scope="module")
def produced(tiny_scene, tmp_path_factory):
    """The submaps two agents make of the tiny scene (mapped once for every test here)."""
    cfg = load_config("synthetic", FAST)
    ds = load_dataset("auto", tiny_scene)
    out = {}
    for agent_id in (0, 1):
        _, agent, writer = run_agent(cfg, ds.agents[agent_id], agent_id, tmp_path_factory.mktemp("agents"), RUN, progress=False)
        out[agent_id] = writer.messages
    assert all(len(m) >= 2 for m in out.values())
    return out


@pytest.mark.slow
def test_server_rejects_malformed_messages_and_still_merges(tiny_scene, tmp_path, produced):
    cfg = load_config("synthetic", FAST)
    ds = load_dataset("auto", tiny_scene)

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    out = tmp_path / "server"
    result: dict = {}
    threads_before = torch.get_num_threads()
    torch.set_num_threads(1)
    set_open3d_threads(1)  # as a server started with OMP_NUM_THREADS=1 beside two agents

    def serve() -> None:  # the final merge switches to merge_threads (what `coko run` passes: every core)
        result.update(summary=run_server(cfg, endpoint, out, expect=2, run_id=RUN, progress=False, idle_timeout_s=120,
                                         merge_threads=2))
        result["merge_threads"] = torch.get_num_threads()
        result["open3d_threads"] = open3d().utility.get_max_threads()

    server = threading.Thread(target=serve, daemon=True)
    server.start()

    valid = encode(produced[1][0])
    bad = _malformed(valid)
    raw = _raw_client(endpoint)
    try:
        for agent_id, messages in produced.items():
            with AgentLink(endpoint, RUN, agent_id, ack_timeout_s=1.0) as link:
                link.send_submap(messages[0])
                assert link.wait_all_acked(60), "the server did not come up"
                if agent_id == 0:  # the server is up and subscribed: now the hostile traffic
                    # Blocking puts: Zenoh's default drops under congestion, and every one must arrive.
                    put = lambda key, data: raw.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)  # noqa: E731
                    for data in bad.values():
                        put(key_expr(RUN, 1, "submap", 0), data)
                    put("coko/robust/agent/7/submap/abc", valid)  # a key that does not parse
                    put(key_expr(RUN, 0, "submap", 0), valid)  # agent 1's submap on agent 0's key
                for msg in messages[1:]:
                    link.send_submap(msg)
                link.send_done(DoneMessage(RUN, agent_id, len(messages), len(ds.agents[agent_id])))
                assert link.wait_all_acked(60), f"agent {agent_id}: not every message was acknowledged"
        server.join(timeout=300)
    finally:
        raw.close()
        torch.set_num_threads(threads_before)
        set_open3d_threads(omp_threads())
    assert not server.is_alive(), "the server did not finish"
    assert result["merge_threads"] == 2
    assert result["open3d_threads"] == min(2, os.cpu_count() or 1)  # Open3D clamps the limit to the cores
    summary = result["summary"]
    rejected = summary["transport"]["rejected"]
    # One rejection per hostile message, each with its own reason (the unparsable key is dropped
    # by the link itself, before the server sees it).
    assert {"truncated", "bad_frame", "bad_version", "bad_payload", "non_finite", "bad_dtype", "key_mismatch"} <= set(rejected), rejected
    assert sum(rejected.values()) == len(bad) + 1, rejected
    assert (out / "map.ply").stat().st_size > 0 and (out / "server.json").is_file()
    assert 0 in summary["merged_agents"]
    stored = sorted(p.name for p in (out / "store").rglob("*.coko"))
    assert len(stored) == sum(len(m) for m in produced.values())


@pytest.mark.slow
def test_signed_run_rejects_impersonation_and_unsigned_messages(tiny_scene, tmp_path, produced, monkeypatch):
    """With an HMAC secret on both ends: agent 1's correctly signed submap published on agent 0's
    key is rejected as key_mismatch (a shared secret does not let one agent speak for another; the
    Zenoh ACL of docs/deployment.md stops it before the server), unsigned and wrongly signed
    messages as unsigned / bad_signature, each counted once; the valid run still completes."""
    secret_file = tmp_path / "coko.secret"
    secret_file.write_text("0123456789abcdef0123456789abcdef\n")
    secret_file.chmod(0o600)
    monkeypatch.delenv("COKO_HMAC_SECRET", raising=False)
    cfg = load_config("synthetic", FAST + [f"transport.hmac_secret_file={secret_file}"])
    secret = b"0123456789abcdef0123456789abcdef"
    ds = load_dataset("auto", tiny_scene)

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    out = tmp_path / "server"
    result: dict = {}
    server = threading.Thread(target=lambda: result.update(summary=run_server(cfg, endpoint, out, expect=2, run_id=RUN, progress=False,
                                                                                 idle_timeout_s=120)), daemon=True)
    server.start()
    agent1_submap = produced[1][0]
    hostile = [
        (key_expr(RUN, 0, "submap", agent1_submap.submap_id), encode(agent1_submap, secret=secret)),  # agent 1 speaking on agent 0's key
        (key_expr(RUN, 1, "submap", agent1_submap.submap_id), encode(agent1_submap)),  # unsigned
        (key_expr(RUN, 1, "submap", agent1_submap.submap_id), encode(agent1_submap, secret=b"a-guessed-secret-0123456789ab")),
    ]
    raw = _raw_client(endpoint)
    try:
        for agent_id, messages in produced.items():
            with AgentLink(endpoint, RUN, agent_id, ack_timeout_s=1.0, secret=secret) as link:
                link.send_submap(messages[0])
                assert link.wait_all_acked(60), "the server did not come up (or its acks did not verify)"
                if agent_id == 0:
                    for key, data in hostile:
                        raw.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)
                for msg in messages[1:]:
                    link.send_submap(msg)
                link.send_done(DoneMessage(RUN, agent_id, len(messages), len(ds.agents[agent_id])))
                assert link.wait_all_acked(60), f"agent {agent_id}: not every message was acknowledged"
        server.join(timeout=300)
    finally:
        raw.close()
    assert not server.is_alive(), "the server did not finish"
    transport = result["summary"]["transport"]
    assert transport["rejected"] == {"key_mismatch": 1, "unsigned": 1, "bad_signature": 1}, transport["rejected"]
    assert transport["signed"] is True
    assert 0 in result["summary"]["merged_agents"] and (out / "map.ply").stat().st_size > 0
    stored = sorted((out / "store").rglob("*.coko"))
    assert len(stored) == sum(len(m) for m in produced.values())
    assert all("signature" in _unpack(p.read_bytes())[0] for p in stored)
    assert str(secret_file) in (out / "config.yaml").read_text() and secret.decode() not in (out / "config.yaml").read_text()
