"""The server as a network node (`coko server`): receive, store, acknowledge, merge, answer.

Two threads, so that a slow registration never delays an acknowledgement:
  network (this thread; Zenoh callbacks only enqueue): message -> decode + validate
    (SubmapStore.put; a bad message is logged with its reason and counted, and the server carries
    on) -> atomic write to the store -> acknowledge -> new submaps go to the pipeline queue;
  pipeline worker: the incremental pipeline per submap (loop detection, registration, pose graph).
When every expected agent has said `done`, all of its submaps are in and the worker is idle:
final solve, merge, refine, write the map and trajectories, send each agent its pose corrections.

`resume=True` re-reads the store first (after a crash): the submaps in it go through the pipeline
again, and agents whose messages were never acknowledged resend them (deduplicated on arrival).
Stored files that fail re-validation are listed in server.json ("resume_corrupt") and left on disk.

With an HMAC secret (`transport.hmac_secret_file` or COKO_HMAC_SECRET) unsigned or wrongly signed
messages are rejected and counted like any other bad message, acks and pose corrections are
signed, and the store re-verifies signatures on --resume. `zenoh_config` is a user's Zenoh config
file (TLS, authentication, access control) merged under ours.

Progress (`progress=True`): on a terminal, the merge and refinement bars; when stderr is not a
terminal, a `server_line` at most every `cokoslam.progress.LINE_INTERVAL_S` seconds instead, and a
final one.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import queue
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from cokoslam.fileio import write_atomic
from cokoslam.config.schema import CokoConfig
from cokoslam.progress import LineReporter, format_duration, is_terminal
from cokoslam.threads import set_open3d_threads
from cokoslam.transport.limits import WireError, WireLimits
from cokoslam.transport.messages import DoneMessage, HeartbeatMessage, Message, SubmapMessage

log = logging.getLogger(__name__)

POSES_VERSION = 1  # the end-of-run pose correction; a correction sent during the run would take the next version


def wire_limits(cfg: CokoConfig) -> WireLimits:
    """The decoder's caps with transport.max_message_mb as the largest message (MiB) the server takes."""
    return dataclasses.replace(WireLimits(), max_message_bytes=int(cfg.transport.max_message_mb * 1024 * 1024))


@dataclass
class ServerState:
    """What the server has seen, per agent; written to server_status.json for progress displays."""

    submaps: dict[int, set[int]] = field(default_factory=dict)
    done: dict[int, DoneMessage] = field(default_factory=dict)
    last_seen: dict[int, float] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=dict)
    duplicates: int = 0
    loops_proposed: int = 0
    loops_accepted: int = 0
    registered: int = 0  # submaps through the pipeline (loop detection, registration)
    merged_agents: list[int] = field(default_factory=list)  # from the latest pose-graph solve
    stage: str = "waiting"

    def complete(self, expect: int | None) -> bool:
        agents = set(self.submaps) | set(self.done)
        if not agents or (expect is not None and len(self.done) < expect):
            return False
        return all(a in self.done and len(self.submaps.get(a, ())) >= self.done[a].n_submaps for a in agents)

    def as_dict(self) -> dict:
        return {"stage": self.stage, "submaps": {str(a): len(s) for a, s in sorted(self.submaps.items())},
                "done": sorted(self.done), "rejected": self.rejected, "duplicates": self.duplicates,
                "loops_proposed": self.loops_proposed, "loops_accepted": self.loops_accepted,
                "registered": self.registered, "merged_agents": list(self.merged_agents)}


class Handled(NamedTuple):
    """What `MessageHandler.handle` did with one message: the decoded message and whether it was new."""

    msg: Message
    is_new: bool


class MessageHandler:
    """The server's network side for one received (key, bytes): decode and validate and store
    (`SubmapStore.put`), acknowledge, hand new submaps to `ingest`, record done messages and
    heartbeats in `state`. A heartbeat also tells `link` the agent is alive and which pose
    correction version it applied (`ServerLink.confirm_poses`). A bad message is counted in
    `state.rejected` by reason and logged; `handle` then returns None. The transport tests drive
    this same handler."""

    def __init__(self, store, link, state: ServerState, ingest: Callable[[SubmapMessage], None]) -> None:
        self.store = store
        self.link = link
        self.state = state
        self.ingest = ingest

    def acknowledge(self, msg: SubmapMessage | DoneMessage, is_new: bool) -> None:
        """Ack a stored submap or done message; the ack names the version the store holds."""
        self.link.send_ack(self.store.ack_for(msg))

    def handle(self, key: str, data: bytes) -> Handled | None:
        state = self.state
        try:
            msg, is_new = self.store.put(data, key=key)
        except WireError as exc:
            state.rejected[exc.reason] = state.rejected.get(exc.reason, 0) + 1
            log.warning("rejected a message on %s: %s", key, exc)
            return None
        if isinstance(msg, SubmapMessage):
            self.acknowledge(msg, is_new)
            if is_new:
                self.ingest(msg)
            else:
                state.duplicates += 1
        elif isinstance(msg, DoneMessage):
            self.acknowledge(msg, is_new)
            if msg.agent_id not in state.done:
                log.info("agent %d done: %d submaps, %d frames", msg.agent_id, msg.n_submaps, msg.frames)
            state.done[msg.agent_id] = msg
        elif isinstance(msg, HeartbeatMessage):
            state.last_seen[msg.agent_id] = time.time()
            self.link.heard_from(msg.agent_id)
            if msg.poses_version > 0:
                self.link.confirm_poses(msg.agent_id, msg.poses_version)
        else:
            state.rejected["unexpected_kind"] = state.rejected.get("unexpected_kind", 0) + 1
            log.warning("ignored a %s message from %s (agents do not send those)", msg.kind, key)
            return None
        return Handled(msg, is_new)


def deliver_pose_corrections(link, handler: MessageHandler, corrections: list, timeout_s: float, silent_s: float) -> dict:
    """Send every correction and keep resending (bounded backoff, `ServerLink.resend_poses`) while
    handling what arrives, until each agent's heartbeat confirms its version, or the agent has
    been silent for `silent_s` (it left), or `timeout_s` passes. Returns {"version", "confirmed",
    "unconfirmed", "resent"} for server.json."""
    t0 = time.monotonic()
    for msg in corrections:
        link.send_poses(msg)
    resent = 0
    while (pending := link.poses_pending()) and time.monotonic() - t0 < timeout_s:
        now = time.monotonic()
        if all(now - max(t0, link.last_heard(a) or t0) > silent_s for a in pending):
            break  # every agent still unconfirmed has gone quiet
        for key, data in link.messages(0.05):
            handler.handle(key, data)
        resent += link.resend_poses()
    pending = link.poses_pending()
    for agent_id, version in pending.items():
        log.warning("agent %d never confirmed pose correction version %d", agent_id, version)
    return {"version": max((m.version for m in corrections), default=0),
            "confirmed": sorted(m.agent_id for m in corrections if m.agent_id not in pending),
            "unconfirmed": sorted(pending), "resent": resent}


def server_line(st: dict) -> str:
    """One progress line from a status dict (`ServerState.as_dict`, i.e. server_status.json); the
    launcher prints the same line from the server's status file."""
    per_agent = st.get("submaps", {})
    received = sum(per_agent.values())
    parts = [st.get("stage", "?"),
             f"submaps received {received}" + (f" ({', '.join(f'agent {a}: {n}' for a, n in per_agent.items())})" if per_agent else ""),
             f"registered {st.get('registered', 0)}",
             f"loops {st.get('loops_accepted', 0)} accepted / {st.get('loops_proposed', 0) - st.get('loops_accepted', 0)} rejected"]
    if st.get("merged_agents"):
        parts.append(f"merged agents {st['merged_agents']}")
    if st.get("done"):
        parts.append(f"agents done {st['done']}")
    bad = sum(st.get("rejected", {}).values())
    if bad or st.get("duplicates"):
        parts.append(f"{bad} bad messages, {st.get('duplicates', 0)} duplicates")
    return ", ".join(parts)


def final_server_line(summary: dict, seconds: float) -> str:
    """The last progress line, from the server summary (server.json)."""
    accepted, proposed = summary.get("loops_accepted", 0), summary.get("loops_proposed", 0)
    return (f"finished, merged agents {summary.get('merged_agents', [])}, unmerged {summary.get('unmerged_agents', [])}, "
            f"loops {accepted} accepted / {proposed - accepted} rejected, "
            f"{summary.get('gaussians', {}).get('refined', '?')} Gaussians in the map, {format_duration(seconds)}")


def run_server(cfg: CokoConfig, listen: str, out_dir: Path, resume: bool = False, expect: int | None = None,
               run_id: str | None = None, progress: bool = True, idle_timeout_s: float | None = None,
               zenoh_config: Path | None = None, ack_link=None, merge_threads: int | None = None) -> dict:
    """Serve until every agent is done; returns the server summary (also in out_dir/server.json).
    `merge_threads`: threads for the registrations still queued when every agent is done (Open3D's)
    and for the final solve, merge and refinement (torch's, OpenMP's and Open3D's; default: as
    started). A launcher that split the cores between the agents and the server passes all of them:
    the agents are done then, and the refinement is the run's last long step.
    `ack_link`: a LinkModel injecting faults into acks and pose corrections (tests).
    Over 80 lines: the node's whole lifetime (resume, receive loop, finish, delivery) reads in order here."""
    from cokoslam.server.live_view import server_live_view
    from cokoslam.server.pipeline import ServerPipeline
    from cokoslam.server.store import SubmapStore
    from cokoslam.transport.server_link import ServerLink
    from cokoslam.transport.signing import resolve_secret

    from cokoslam.config.loader import dump_config

    out_dir.mkdir(parents=True, exist_ok=True)
    if not (out_dir / "config.yaml").exists():  # `coko eval` reads the run's config from here
        dump_config(cfg, out_dir / "config.yaml")
    secret = resolve_secret(cfg.transport.hmac_secret_file)
    limits = wire_limits(cfg)
    store = SubmapStore(out_dir / "store", limits=limits, secret=secret)
    lines = LineReporter() if progress and not is_terminal(sys.stderr) else None
    pipeline = ServerPipeline.from_config(cfg, out_dir, progress=progress and lines is None)
    # The live view (None when live.enabled is false); the agents' recordings carry the same id, the run id.
    pipeline.live = server_live_view(cfg, out_dir, run_id or out_dir.resolve().name)
    t0 = time.monotonic()
    state = ServerState()
    status_path = out_dir / "server_status.json"

    work: queue.Queue[SubmapMessage | None] = queue.Queue()
    failure: list[BaseException] = []
    # How often this process handed each submap to the pipeline (server.json "pipeline_add_submap"):
    # every submap exactly once, whether it came from the store on --resume or over the network.
    registered: dict[str, int] = {}

    def worker() -> None:
        while (msg := work.get()) is not None:
            try:
                state.stage = f"registering agent {msg.agent_id} submap {msg.submap_id}"
                node = f"{msg.agent_id}/{msg.submap_id}"
                registered[node] = registered.get(node, 0) + 1
                records = pipeline.add_submap(msg)
                for rec in records:
                    state.loops_proposed += 1
                    state.loops_accepted += bool(rec.accepted)
                state.registered += 1
                if any(rec.accepted for rec in records):  # add_submap solved then: solve() returns that result
                    state.merged_agents = list(pipeline.solve().merged_agents)
            except BaseException as exc:  # noqa: BLE001 - reported by the main thread
                failure.append(exc)
                return
            finally:
                work.task_done()
            state.stage = "waiting"

    def ingest(msg: SubmapMessage) -> None:
        state.submaps.setdefault(msg.agent_id, set()).add(msg.submap_id)
        work.put(msg)

    thread = threading.Thread(target=worker, name="coko-server-pipeline", daemon=True)
    thread.start()
    resume_corrupt: list[dict] = []
    resumed_submaps = 0
    if resume:
        submaps, done = store.load()
        resume_corrupt = [{"path": str(c.path), "reason": c.reason} for c in store.corrupt]
        log.info("resuming from %s: %d submaps, %d agents done, %d corrupt file(s) skipped", store.folder, len(submaps), len(done),
                 len(resume_corrupt))
        for msg in submaps:
            ingest(msg)
        state.done.update(done)
        resumed_submaps = len(submaps)

    with ServerLink(listen, run_id=run_id, max_message_bytes=limits.max_message_bytes, secret=secret, zenoh_config=zenoh_config,
                    ack_link=ack_link, resend_s=cfg.transport.ack_timeout_s) as link:
        handler = MessageHandler(store, link, state, ingest)
        log.info("server listening on %s (run %s), writing to %s", listen, run_id or "any", out_dir)
        last_activity = time.monotonic()
        cores_free = False
        while not (state.complete(expect) and work.unfinished_tasks == 0):
            if failure:
                raise failure[0]
            if merge_threads and not cores_free and state.complete(expect):
                # The agents are done: the registrations still queued may use their cores (Open3D's
                # limit is process-wide, so the worker's next call sees it).
                cores_free = True
                log.info("agents done: Open3D on %d threads for the remaining registrations", merge_threads)
                set_open3d_threads(merge_threads)
            write_atomic(status_path, json.dumps(state.as_dict()).encode(), durable=False)
            if lines is not None:
                lines.report("server", lambda: server_line(state.as_dict()))
            item = link.next_message(timeout_s=0.5)
            if item is None:
                if idle_timeout_s is not None and time.monotonic() - last_activity > idle_timeout_s:
                    raise TimeoutError(f"server: no message for {idle_timeout_s:.0f} s and not every agent is done ({state.as_dict()})")
                continue
            last_activity = time.monotonic()
            handler.handle(*item)

        work.put(None)
        thread.join()
        if failure:
            raise failure[0]
        state.stage = "merging"
        write_atomic(status_path, json.dumps(state.as_dict()).encode(), durable=False)
        if lines is not None:
            lines.report("server", server_line(state.as_dict()), final=True)
        if merge_threads is not None and merge_threads > 0:
            import torch

            log.info("final merge on %d threads (was %d)", merge_threads, torch.get_num_threads())
            torch.set_num_threads(merge_threads)  # torch's and the native kernels' OpenMP threads
            set_open3d_threads(merge_threads)
        summary = pipeline.finish()
        if pipeline.live is not None:
            pipeline.live.close()
        corrections = [dataclasses.replace(pipeline.pose_corrections(a), version=POSES_VERSION) for a in sorted(state.done)]
        state.stage = "sending pose corrections"
        poses = deliver_pose_corrections(link, handler, corrections, timeout_s=cfg.transport.done_timeout_s,
                                         silent_s=max(3 * cfg.transport.heartbeat_s, 2 * cfg.transport.ack_timeout_s))
        summary["transport"] = {"poses": poses, "rejected": state.rejected, "duplicates": state.duplicates, "sent": link.bytes_report(),
                                "ack_faults": None if ack_link is None else ack_link.as_dict(),
                                "link": dict(link.stats), "signed": secret is not None, "resume_corrupt": resume_corrupt,
                                "resumed_submaps": resumed_submaps, "stored_submaps": len(store),
                                "pipeline_add_submap": dict(sorted(registered.items()))}
        write_atomic(out_dir / "server.json", json.dumps(summary, indent=1).encode())
        state.stage = "finished"
        write_atomic(status_path, json.dumps(state.as_dict()).encode(), durable=False)
        if lines is not None:
            lines.report("server", final_server_line(summary, time.monotonic() - t0), final=True)
        time.sleep(0.2)  # let Zenoh flush the last acks before the session closes
    return summary
