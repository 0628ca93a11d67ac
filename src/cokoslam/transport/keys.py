"""Key expressions of the Coko transport: one function builds them all (`key_expr`), one parses
what arrives (`parse_key`), and `check_key` holds a message to the key it came on. No Zenoh here:
the server's store imports this to parse keys.

    agent -> server   coko/<run>/agent/<i>/submap/<k>   coko/<run>/agent/<i>/done   coko/<run>/agent/<i>/heartbeat
    server -> agent   coko/<run>/agent/<i>/ack           coko/<run>/agent/<i>/poses
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from cokoslam.errors import TransportError
from cokoslam.transport.decoding import decode
from cokoslam.transport.frame import parse_header
from cokoslam.transport.limits import WireError, WireLimits
from cokoslam.transport.messages import Message

AGENT_KINDS = ("submap", "done", "heartbeat")  # agent -> server
SERVER_KINDS = ("ack", "poses")  # server -> agent
DONE_SUBMAP_ID = -1  # the submap id an ack for a DoneMessage carries

# Zenoh key-expression chunks must not contain '/', '*', '$', '?', '#'; we allow a safe subset.
_RUN_ID_RE = re.compile(r"^[A-Za-z0-9_.\-]{1,128}$")
_INT_RE = re.compile(r"^(0|[1-9][0-9]{0,9})$")


def key_expr(run_id: str, agent_id: int, kind: str, submap_id: int | None = None) -> str:
    """The key expression of one message kind of one agent. `submap_id` is required for (only) submaps."""
    if not isinstance(run_id, str) or not _RUN_ID_RE.match(run_id):
        raise TransportError(f"run id {run_id!r} is not usable in a key expression (letters, digits, '_', '.', '-'; 1-128 chars)")
    if isinstance(agent_id, bool) or not isinstance(agent_id, int) or agent_id < 0:
        raise ValueError(f"agent id must be a non-negative integer, got {agent_id!r}")
    if kind not in AGENT_KINDS + SERVER_KINDS:
        raise ValueError(f"unknown message kind {kind!r}")
    if kind == "submap":
        if isinstance(submap_id, bool) or not isinstance(submap_id, int) or submap_id < 0:
            raise ValueError(f"a submap key needs a non-negative submap id, got {submap_id!r}")
        return f"coko/{run_id}/agent/{agent_id}/submap/{submap_id}"
    if submap_id is not None:
        raise ValueError(f"a {kind} key takes no submap id")
    return f"coko/{run_id}/agent/{agent_id}/{kind}"


@dataclass(frozen=True)
class KeyInfo:
    """What a received key expression says; `submap_id` is None except for submaps."""

    run_id: str
    agent_id: int
    kind: str
    submap_id: int | None


def parse_key(key: str) -> KeyInfo:
    """Parse a received key expression; anything not built by `key_expr` raises WireError('bad_key')."""
    parts = key.split("/") if isinstance(key, str) else []
    ok = len(parts) in (5, 6) and parts[0] == "coko" and parts[2] == "agent" and bool(_RUN_ID_RE.match(parts[1])) and bool(_INT_RE.match(parts[3]))
    if ok and len(parts) == 6:
        ok = parts[4] == "submap" and bool(_INT_RE.match(parts[5]))
    if ok and len(parts) == 5:
        ok = parts[4] in AGENT_KINDS + SERVER_KINDS and parts[4] != "submap"
    if not ok:
        raise WireError("bad_key", f"key expression {str(key)[:160]!r} is not a Coko key")
    submap_id = int(parts[5]) if len(parts) == 6 else None
    return KeyInfo(parts[1], int(parts[3]), parts[4], submap_id)


def check_key(key: str, msg: Message) -> KeyInfo:
    """Reject a message whose key disagrees with its own header (run, agent, kind, submap)."""
    info = parse_key(key)
    if info.run_id != msg.run_id or info.agent_id != msg.agent_id or info.kind != msg.kind:
        raise WireError("key_mismatch", f"key {key!r} carries a {msg.kind} of run {msg.run_id!r} agent {msg.agent_id}"[:200])
    if info.kind == "submap" and info.submap_id != msg.submap_id:
        raise WireError("key_mismatch", f"key {key!r} carries submap {msg.submap_id}")
    return info


def decode_checked(key: str, data: bytes, limits: WireLimits = WireLimits(), secret: bytes | None = None) -> Message:
    """`wire.decode` (verifying the signature when `secret` is given) plus `check_key`: the one call
    a receiver needs. Raises WireError."""
    msg = decode(data, limits, secret)
    check_key(key, msg)
    return msg


def message_hash(data: bytes) -> str:
    """The content hash in an encoded message's header (validates the frame and the hash)."""
    header, _ = parse_header(data)
    return header["content_hash"]
