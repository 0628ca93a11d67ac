"""Zenoh's own access control and TLS under our links (docs/deployment.md), on loopback: a user's
Zenoh config file is merged under ours (`zenoh_config=`, `coko server|agent --zenoh-config`), the
router's access_control lets each agent subject put only under its own keys, and an agent whose
subject is allowed only agent/0 cannot deliver to agent/1's keys. Subjects by username/password
(usrpwd) over tcp, and by certificate common name over TLS with mutual authentication."""

import importlib.util
import json
import logging
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cokoslam.errors import TransportError
from cokoslam.transport.zenoh_link import AgentLink, ServerLink, open_client, key_expr


def _load_link_tests():
    """Server, submap and free_endpoint of test_zenoh_link.py (one minimal server loop for all)."""
    spec = importlib.util.spec_from_file_location("_coko_test_zenoh_link_helpers", Path(__file__).with_name("test_zenoh_link.py"))
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


_link_tests = _load_link_tests()
RUN = _link_tests.RUN
Server, submap = _link_tests.Server, _link_tests.submap


def acl(run_id: str, agents: dict[int, dict]) -> dict:
    """access_control for the router: agent i's subject may put its submaps, done and heartbeats
    and subscribe to its own ack and poses; the router may send those to it; all else is denied.
    `agents[i]` is the subject's matcher, e.g. {"usernames": ["agent0"]} or {"cert_common_names": ["agent0"]}."""
    rules, subjects, policies = [], [], []
    for i, matcher in agents.items():
        own = f"coko/{run_id}/agent/{i}"
        rules += [
            {"id": f"agent{i}-put", "messages": ["put"], "flows": ["ingress"], "permission": "allow",
             "key_exprs": [f"{own}/submap/*", f"{own}/done", f"{own}/heartbeat"]},
            {"id": f"agent{i}-subscribe", "messages": ["declare_subscriber"], "flows": ["ingress"], "permission": "allow",
             "key_exprs": [f"{own}/ack", f"{own}/poses"]},
            {"id": f"agent{i}-receive", "messages": ["put"], "flows": ["egress"], "permission": "allow",
             "key_exprs": [f"{own}/ack", f"{own}/poses"]},
        ]
        subjects.append({"id": f"agent{i}", **matcher})
        policies.append({"rules": [f"agent{i}-put", f"agent{i}-subscribe", f"agent{i}-receive"], "subjects": [f"agent{i}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def write_json5(path: Path, config: dict) -> Path:
    path.write_text("// written by test_zenoh_acl.py\n" + json.dumps(config, indent=1))
    return path


def delivered(srv, agent_id: int, submap_id: int, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if any(p[1:3] == (agent_id, submap_id) for p in srv.puts):
            return True
        time.sleep(0.02)
    return False


# ----------------------------------------------------------------------------------------------
# username / password over tcp
# ----------------------------------------------------------------------------------------------
@pytest.fixture
def usrpwd(tmp_path):
    """(server config, {agent id: client config}) files: users agent0 and agent1, one ACL."""
    (tmp_path / "users.txt").write_text("agent0:pass-zero\nagent1:pass-one\n")
    server = write_json5(tmp_path / "server.json5", {
        "transport": {"auth": {"usrpwd": {"dictionary_file": str(tmp_path / "users.txt")}}},
        "access_control": acl(RUN, {0: {"usernames": ["agent0"]}, 1: {"usernames": ["agent1"]}}),
    })
    clients = {i: write_json5(tmp_path / f"agent{i}.json5", {"transport": {"auth": {"usrpwd": {"user": f"agent{i}", "password": pw}}}})
               for i, pw in ((0, "pass-zero"), (1, "pass-one"))}
    return server, clients


def test_agent_allowed_only_its_own_keys_cannot_deliver_to_another_agents(usrpwd, tmp_path):
    server_config, clients = usrpwd
    endpoint = _link_tests.free_endpoint()
    srv = Server(endpoint, tmp_path / "store", zenoh_config=server_config)
    try:
        with AgentLink(endpoint, RUN, 0, ack_timeout_s=0.3, connect_timeout_s=5.0, zenoh_config=clients[0]) as own:
            own.send_submap(submap(agent_id=0, submap_id=0))
            assert own.wait_all_acked(5.0), "agent 0 could not deliver to its own keys (or receive its ack)"
        # agent 0's credentials, posing as agent 1 with a well-formed agent-1 submap on agent 1's key
        with AgentLink(endpoint, RUN, 1, ack_timeout_s=0.3, connect_timeout_s=5.0, zenoh_config=clients[0]) as impostor:
            impostor.send_submap(submap(agent_id=1, submap_id=0))
            assert not impostor.wait_all_acked(1.5)
        assert not delivered(srv, 1, 0, 0.5), "the router let agent 0's subject put on agent 1's keys"
        # the real agent 1 still can
        with AgentLink(endpoint, RUN, 1, ack_timeout_s=0.3, connect_timeout_s=5.0, zenoh_config=clients[1]) as real:
            real.send_submap(submap(agent_id=1, submap_id=0))
            assert real.wait_all_acked(5.0)
        assert srv.rejected == [] and sorted(p[1:3] for p in srv.puts) == [(0, 0), (1, 0)]
    finally:
        srv.close()


def test_wrong_password_or_none_cannot_connect(usrpwd, tmp_path):
    server_config, _ = usrpwd
    endpoint = _link_tests.free_endpoint()
    bad = write_json5(tmp_path / "bad.json5", {"transport": {"auth": {"usrpwd": {"user": "agent0", "password": "guess"}}}})
    with ServerLink(endpoint, RUN, zenoh_config=server_config):
        for config in (bad, None):
            with pytest.raises(TransportError, match="cannot reach the Coko server"):
                open_client(endpoint, 1.0, config)


def test_user_config_merged_under_ours(tmp_path):
    """Keys the file sets win (here the listen endpoint); ours fill the rest; a wrong mode, a
    missing or malformed file are TransportErrors naming the file."""
    endpoint = _link_tests.free_endpoint()
    other = _link_tests.free_endpoint()
    config = write_json5(tmp_path / "router.json5", {"listen": {"endpoints": [other]}})
    with ServerLink(endpoint, RUN, zenoh_config=config):
        raw = open_client(other, 5.0)  # the file's endpoint is the one listening
        raw.close()
        with pytest.raises(TransportError):
            open_client(endpoint, 0.5)
    client_mode = write_json5(tmp_path / "client.json5", {"mode": "client"})
    with pytest.raises(TransportError, match="sets mode client, but this end of a Coko link must be a router"):
        ServerLink(endpoint, RUN, zenoh_config=client_mode)
    with pytest.raises(TransportError, match="Zenoh config file not found"):
        ServerLink(endpoint, RUN, zenoh_config=tmp_path / "absent.json5")
    (tmp_path / "broken.json5").write_text("{ listen: ")
    with pytest.raises(TransportError, match="broken.json5: not a valid Zenoh config"):
        ServerLink(endpoint, RUN, zenoh_config=tmp_path / "broken.json5")


# ----------------------------------------------------------------------------------------------
# TLS with client certificates: subjects by certificate common name
# ----------------------------------------------------------------------------------------------
def _make_certs(folder: Path) -> dict[str, Path]:
    """A throw-away CA, a server certificate for localhost/127.0.0.1, client certificates CN=agent0 and CN=agent1."""
    folder.mkdir()

    def openssl(*args):
        subprocess.run(["openssl", *args], cwd=folder, check=True, capture_output=True)

    openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-keyout", "ca.key", "-out", "ca.pem",
            "-days", "1", "-subj", "/CN=coko-test-ca")
    for name, san in (("server", "DNS:localhost,IP:127.0.0.1"), ("agent0", "DNS:agent0"), ("agent1", "DNS:agent1")):
        (folder / f"{name}.ext").write_text(f"subjectAltName={san}\nbasicConstraints=CA:FALSE\nextendedKeyUsage=serverAuth,clientAuth\n")
        openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-keyout", f"{name}.key", "-out", f"{name}.csr",
                "-subj", f"/CN={name}")
        openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-out", f"{name}.pem",
                "-days", "1", "-extfile", f"{name}.ext")
    return {p.stem if p.suffix == ".pem" else p.name: p for p in folder.iterdir()}


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command to make test certificates")
def test_tls_mtls_and_certificate_common_name_acl(tmp_path):
    certs = _make_certs(tmp_path / "certs")
    port = _link_tests.free_endpoint().rsplit(":", 1)[1]
    server_config = write_json5(tmp_path / "server.json5", {
        "transport": {"link": {"tls": {"root_ca_certificate": str(certs["ca"]), "listen_certificate": str(certs["server"]),
                                       "listen_private_key": str(certs["server.key"]), "enable_mtls": True}}},
        "access_control": acl(RUN, {0: {"cert_common_names": ["agent0"]}, 1: {"cert_common_names": ["agent1"]}}),
    })

    def client_config(name: str | None) -> Path:
        tls = {"root_ca_certificate": str(certs["ca"])}
        if name is not None:
            tls |= {"connect_certificate": str(certs[name]), "connect_private_key": str(certs[f"{name}.key"]), "enable_mtls": True}
        return write_json5(tmp_path / f"client-{name}.json5", {"transport": {"link": {"tls": tls}}})

    srv = Server(f"tls/127.0.0.1:{port}", tmp_path / "store", zenoh_config=server_config)
    endpoint = f"tls/localhost:{port}"  # the name in the server certificate
    try:
        with AgentLink(endpoint, RUN, 0, ack_timeout_s=0.3, connect_timeout_s=5.0, zenoh_config=client_config("agent0")) as own:
            own.send_submap(submap(agent_id=0, submap_id=0))
            assert own.wait_all_acked(5.0)
        with AgentLink(endpoint, RUN, 1, ack_timeout_s=0.3, connect_timeout_s=5.0, zenoh_config=client_config("agent0")) as impostor:
            impostor.send_submap(submap(agent_id=1, submap_id=0))
            assert not impostor.wait_all_acked(1.5)
        assert not delivered(srv, 1, 0, 0.5)
        with pytest.raises(TransportError):  # mTLS: no client certificate, no connection
            open_client(endpoint, 1.0, client_config(None))
        with pytest.raises(TransportError):  # no TLS settings at all: the server certificate is not trusted
            open_client(endpoint, 1.0)
        assert srv.rejected == [] and [p[1:3] for p in srv.puts] == [(0, 0)]
    finally:
        srv.close()


def test_acl_rules_name_the_key_expressions_we_use():
    rules = acl("r", {3: {"usernames": ["agent3"]}})["rules"]
    puts = next(r for r in rules if r["id"] == "agent3-put")["key_exprs"]
    assert key_expr("r", 3, "submap", 12).startswith(puts[0][:-1]) and key_expr("r", 3, "done") in puts and key_expr("r", 3, "heartbeat") in puts
    received = next(r for r in rules if r["id"] == "agent3-receive")["key_exprs"]
    assert received == [key_expr("r", 3, "ack"), key_expr("r", 3, "poses")]


def test_pose_corrections_denied_by_access_control_are_counted_and_logged_once(usrpwd, tmp_path, caplog):
    """The router may not send agent 0 its poses (no egress rule): Zenoh drops those puts without a
    word. Agent 0 keeps heartbeating but never confirms the version, so after a few resends the
    server counts the key as denied (bytes["poses"]["denied"], server.json) and logs it once."""
    _, clients = usrpwd
    rules = acl(RUN, {0: {"usernames": ["agent0"]}, 1: {"usernames": ["agent1"]}})
    for rule in rules["rules"]:
        if rule["id"] == "agent0-receive":
            rule["key_exprs"] = [f"coko/{RUN}/agent/0/ack"]
    server_config = write_json5(tmp_path / "server-no-poses.json5", {
        "transport": {"auth": {"usrpwd": {"dictionary_file": str(tmp_path / "users.txt")}}}, "access_control": rules})
    endpoint = _link_tests.free_endpoint()
    srv = Server(endpoint, tmp_path / "store", zenoh_config=server_config, resend_s=0.1)
    try:
        with AgentLink(endpoint, RUN, 0, ack_timeout_s=0.3, heartbeat_s=0.05, connect_timeout_s=5.0, zenoh_config=clients[0]) as own, \
                AgentLink(endpoint, RUN, 1, ack_timeout_s=0.3, heartbeat_s=0.05, connect_timeout_s=5.0, zenoh_config=clients[1]) as other:
            with caplog.at_level(logging.WARNING, logger="cokoslam.transport"):
                srv.link.send_poses(_link_tests.poses(0))
                srv.link.send_poses(_link_tests.poses(1))
                assert _link_tests._wait_for(lambda: srv.link.bytes["poses"]["denied"] == 1, timeout_s=15.0), srv.link.bytes["poses"]
                time.sleep(1.0)  # more resends: still counted and logged once
            assert other.poses_version == 1 and own.poses_version == 0
            assert srv.link.poses_pending() == {0: 1}
            assert srv.link.bytes_report()["denied_keys"] == [f"coko/{RUN}/agent/0/poses"]
    finally:
        srv.close()
    assert srv.link.bytes["poses"]["denied"] == 1 and srv.link.bytes["poses"]["resent"] > 4
    assert len([r for r in caplog.records if "do not get through" in r.getMessage()]) == 1
