"""Agent and server ends of the Zenoh transport (DESIGN §2, §6): one import point for the parts.

- `cokoslam.transport.session`: the Zenoh sessions. The server opens a *router* that listens on one
  endpoint (default `tcp/127.0.0.1:7447`); each agent opens a *client* that connects to it (a star;
  a client reconnects by itself after a server restart). No multicast scouting. A user's Zenoh
  config file (`zenoh_config=`, `coko server|agent --zenoh-config`) brings TLS, mTLS,
  authentication and the router's access control.
- `cokoslam.transport.keys`: key expressions, `check_key`, `decode_checked` (the one call a
  receiver needs), `message_hash`:

      agent -> server   coko/<run>/agent/<i>/submap/<k>   coko/<run>/agent/<i>/done   coko/<run>/agent/<i>/heartbeat
      server -> agent   coko/<run>/agent/<i>/ack           coko/<run>/agent/<i>/poses

- `cokoslam.transport.agent_link`: `AgentLink`, the outbox (at-least-once delivery of submaps and
  done: resent until acked), heartbeats, and the pose corrections (applied once per version).
- `cokoslam.transport.server_link`: `ServerLink`, the receive queue, acks, and pose corrections
  resent with a bounded backoff until the agent's heartbeat confirms their version.
- `cokoslam.transport.counters`: `ByteCounter` (bytes.json; `denied` counts keys whose puts never
  got through to a live peer, the sign of Zenoh access control, which drops them silently).
- `cokoslam.transport.link_model`: the simulated link and its faults (loss, duplication, reordering).

Security (docs/deployment.md): with an HMAC secret every message is signed and every received one
verified (`cokoslam.transport.wire`). Threads: Zenoh calls subscriber callbacks on its own
threads; both links keep those callbacks tiny.
"""

from __future__ import annotations

from cokoslam.transport.agent_link import AgentLink
from cokoslam.transport.counters import ByteCounter
from cokoslam.transport.keys import AGENT_KINDS, DONE_SUBMAP_ID, SERVER_KINDS, KeyInfo, check_key, decode_checked, key_expr, message_hash, parse_key
from cokoslam.transport.server_link import ServerLink
from cokoslam.transport.session import DEFAULT_ENDPOINT, open_client, open_router

__all__ = [
    "AGENT_KINDS", "DEFAULT_ENDPOINT", "DONE_SUBMAP_ID", "SERVER_KINDS", "AgentLink", "ByteCounter", "KeyInfo", "ServerLink",
    "check_key", "decode_checked", "key_expr", "message_hash", "open_client", "open_router", "parse_key",
]
