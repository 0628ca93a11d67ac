"""One agent as a network node (`coko agent`): map a sequence and stream submaps to the server.

The agent connects to the server's Zenoh endpoint, sends every finished submap as soon as it is
finalised (the link keeps it in an outbox and resends until the server acknowledges it), says
`done` at the end, waits until everything is acknowledged and then for the server's pose
corrections (the merged-frame anchor poses of its submaps), which it writes to its folder. Each
submap is encoded once (signed when there is an HMAC secret): the run folder copy, the send and
every resend are the same bytes. The server resends pose corrections until the agent's heartbeats
confirm their version; the agent applies each version once and stays LINGER_HEARTBEATS heartbeats
longer so that a lost confirmation is repeated.

Agent folder (besides what `run_agent` writes): bytes.json (what went on the wire, per message
kind, and the link model's transmission time and injected faults; `denied` per kind),
corrections.json (the server's answer, if any, with its version and how many copies arrived),
checkpoint.json and acked.jsonl (for `--resume`, see `cokoslam.agent.checkpoint`).

`resume=True` (after the agent process was killed): every stored submap of the checkpoint that the
server never acknowledged goes back into the outbox, and mapping continues from the checkpointed
frame; the work since the last finished submap is redone.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

from cokoslam.agent.checkpoint import ACKED, CHECKPOINT, AckLog, Checkpoint, CheckpointError, load_checkpoint
from cokoslam.agent.run import AgentRunResult, run_agent
from cokoslam.config.schema import CokoConfig
from cokoslam.datasets.base import RGBDDataset
from cokoslam.errors import TransportError
from cokoslam.fileio import write_atomic
from cokoslam.transport.messages import DoneMessage

log = logging.getLogger(__name__)

LINGER_HEARTBEATS = 3  # after the pose corrections arrive, heartbeats that confirm them before the agent leaves


def build_link(cfg: CokoConfig, endpoint: str, run_id: str, agent_id: int, zenoh_config: Path | None = None, on_acked=None):
    """The agent's network link from the transport config (the only place that reads it).
    `zenoh_config`: a user's Zenoh config file (TLS, authentication) merged under ours;
    `on_acked`: called with (kind, submap id, hash) of every acknowledged message."""
    from cokoslam.transport.agent_link import AgentLink
    from cokoslam.transport.link_model import LinkModel
    from cokoslam.transport.signing import resolve_secret

    t = cfg.transport
    model = None
    if t.link_rate_mbit is not None or t.link_loss > 0 or t.link_duplicate > 0 or t.link_reorder > 0:
        model = LinkModel(t.link_rate_mbit, t.link_loss, seed=cfg.seed + agent_id, duplicate=t.link_duplicate, reorder=t.link_reorder)
    return AgentLink(endpoint, run_id, agent_id, precision=t.precision, gaussian_codec=t.gaussian_codec, ack_timeout_s=t.ack_timeout_s,
                     heartbeat_s=t.heartbeat_s, link=model, connect_timeout_s=t.connect_timeout_s,
                     secret=resolve_secret(t.hmac_secret_file), zenoh_config=zenoh_config, on_acked=on_acked)


def requeue_unacked(link, folder: Path, ckpt: Checkpoint, acked: set[tuple[str, int, str]]) -> list[int]:
    """Put the stored submaps the checkpoint covers (ids below its next submap id) that the server
    never acknowledged back into the outbox, as stored: the bytes sent before the kill. Later files
    were written after the checkpoint and are redone. A copy without a signature while the link
    has a secret (stored by a run without one) is signed, rewritten and then sent. Returns the
    re-queued submap ids."""
    from cokoslam.transport.frame import parse_header, sign_frame
    from cokoslam.transport.keys import message_hash
    from cokoslam.transport.signing import SIGNATURE_FIELD

    requeued = []
    for submap_id in range(ckpt.next_submap_id):
        path = folder / "submaps" / f"submap_{submap_id:04d}.coko"
        if not path.is_file():
            raise CheckpointError(f"{path}: missing, but the checkpoint says submap {submap_id} was finished")
        data = path.read_bytes()
        if ("submap", submap_id, message_hash(data)) not in acked:
            secret = getattr(link, "secret", None)
            if secret is not None and SIGNATURE_FIELD not in parse_header(data)[0]:
                log.warning("%s: stored without a signature; signing it with this run's secret", path)
                data = sign_frame(data, secret)
                write_atomic(path, data)
            link.requeue_submap(data)
            requeued.append(submap_id)
    return requeued


def run_agent_node(cfg: CokoConfig, seq: RGBDDataset, agent_id: int, endpoint: str, out_dir: Path, run_id: str,
                   progress: bool = True, zenoh_config: Path | None = None, resume: bool = False) -> AgentRunResult:
    folder = out_dir / f"agent_{agent_id}"
    folder.mkdir(parents=True, exist_ok=True)
    ack_log = AckLog(folder / ACKED)
    ckpt = load_checkpoint(folder, run_id, agent_id, len(seq)) if resume else None
    if resume and ckpt is None:
        log.warning("agent %d: --resume but no %s in %s; starting from the first frame", agent_id, CHECKPOINT, folder)
    if ckpt is None:
        ack_log.reset()
    acked = ack_log.acked()
    with build_link(cfg, endpoint, run_id, agent_id, zenoh_config, on_acked=ack_log.record) as link:
        if ckpt is not None:
            requeued = requeue_unacked(link, folder, ckpt, acked)
            log.info("agent %d: resuming; %d finished submap(s), re-sending the %d unacknowledged: %s", agent_id,
                     ckpt.next_submap_id, len(requeued), requeued)
        result, agent, _ = run_agent(cfg, seq, agent_id, out_dir, run_id, progress=progress, send=link.send_encoded,
                                     status_path=folder / "status.json", checkpoint=True, resume_from=ckpt, secret=link.secret)
        link.send_done(DoneMessage(run_id=run_id, agent_id=agent_id, n_submaps=agent.n_submaps, frames=len(seq)))
        acked = link.wait_all_acked(cfg.transport.done_timeout_s)
        write_atomic(folder / "bytes.json", json.dumps(link.bytes_report(), indent=1).encode())
        if not acked:
            raise TransportError(f"agent {agent_id}: the server at {endpoint} did not acknowledge every submap within {cfg.transport.done_timeout_s:.0f} s")
        log.info("agent %d: all %d submaps acknowledged; waiting for pose corrections", agent_id, agent.n_submaps)
        corrections = link.wait_poses(cfg.transport.poses_timeout_s)
        if corrections is not None:  # our heartbeats confirm it; stay for a few, in case one is lost
            link.linger(LINGER_HEARTBEATS * cfg.transport.heartbeat_s)
        poses_report = link.poses_report()
    if corrections is None:
        log.warning("agent %d: no pose corrections from the server within %.0f s", agent_id, cfg.transport.poses_timeout_s)
    else:
        doc = {"merged": bool(corrections.merged), "submap_ids": corrections.submap_ids.tolist(),
               "anchor_poses_merged": corrections.poses.tolist(), "version": corrections.version, "delivery": poses_report}
        write_atomic(folder / "corrections.json", json.dumps(doc, indent=1).encode())
        log.info("agent %d: pose corrections received (merged: %s)", agent_id, corrections.merged)
    return result
