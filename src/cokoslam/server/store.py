"""The server's on-disk submap store (DESIGN §6): a received submap is durable before it is acked.

Layout of the store folder:

    agent_<i>/submap_<k>.coko   the exact wire bytes of submap k of agent i (validated, written atomically)
    agent_<i>/done.json         agent i's done message (written atomically)
    arrivals.jsonl              one line per stored submap, in arrival order (appended, fsync'd)

Every file is written to a temporary name, fsync'd and renamed over its final name, then the
directory is fsync'd, so a crash leaves either the old state or the new one. A submap file is
written before its arrivals line: after a crash between the two, `load` still finds the file (as
an "orphan", ordered after the listed ones). The store deduplicates by (agent, submap, content
hash); for the same (agent, submap) with a different hash it keeps the first version.

With an HMAC secret, only correctly signed messages are stored, the stored bytes keep their
signature (done.json keeps its `signature`), and opening or loading the store verifies it again.
A stored file that no longer validates is reported (logged and listed in `corrupt`, with its
reason), never used and never deleted; when the agent's resend replaces it, the bad copy is kept
beside it as `<name>.corrupt`.
"""

from __future__ import annotations

import hmac
import json
import logging
import os
import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from cokoslam.fileio import _fsync_dir, write_atomic
from cokoslam.transport.messages import AckMessage, DoneMessage, Message, SubmapMessage
from cokoslam.transport.wire import SIGNATURE_FIELD, WireError, WireLimits, decode, encode, parse_header
from cokoslam.transport.keys import DONE_SUBMAP_ID, check_key

log = logging.getLogger(__name__)

ARRIVALS = "arrivals.jsonl"
_SUBMAP_RE = re.compile(r"^submap_(0|[1-9][0-9]*)\.coko$")
_AGENT_RE = re.compile(r"^agent_(0|[1-9][0-9]*)$")


@dataclass(frozen=True)
class CorruptFile:
    """A stored file that failed re-validation: where it is and why (a WireError reason, or a phrase)."""

    path: Path
    reason: str


class SubmapStore:
    """Validated, deduplicated, crash-safe storage of the submaps and done messages agents send.

    Opening a store on an existing folder rebuilds the dedup index from the files there (frame,
    content hash and signature checked), so a restarted server recognises the resends of what it
    already holds and acks them. `load` re-reads and fully re-validates everything for
    `coko server --resume`; `corrupt` lists what failed (at opening, then at the last `load`).
    """

    def __init__(self, folder: Path | str, limits: WireLimits = WireLimits(), secret: bytes | None = None) -> None:
        self.folder = Path(folder)
        self.limits = limits
        self.secret = secret
        self.corrupt: list[CorruptFile] = []
        self.folder.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._hashes: dict[tuple[int, int], str] = {}  # (agent, submap) -> stored content hash
        self._done: dict[int, str] = {}  # agent -> stored done content hash
        self._repair_arrivals()
        self._index()

    # -- paths -----------------------------------------------------------------------------------
    @property
    def arrivals_path(self) -> Path:
        return self.folder / ARRIVALS

    def submap_path(self, agent_id: int, submap_id: int) -> Path:
        return self.folder / f"agent_{agent_id}" / f"submap_{submap_id}.coko"

    def done_path(self, agent_id: int) -> Path:
        return self.folder / f"agent_{agent_id}" / "done.json"

    # -- writing ---------------------------------------------------------------------------------
    def put(self, data: bytes, key: str | None = None) -> tuple[Message, bool]:
        """Validate and store one received message; returns (message, is_new).

        Raises WireError on malformed input (nothing is written then), or when `key` (the Zenoh key
        it came on) disagrees with the header. A duplicate returns (msg, False) and writes nothing;
        a different version of a stored submap or done message is logged and the stored one is
        returned with False. Other kinds (heartbeats) are validated and returned with False, never
        written, so a server can hand every received message to `put`.
        """
        header, _ = parse_header(data, self.limits, self.secret)
        msg = decode(data, self.limits, self.secret)
        if key is not None:
            check_key(key, msg)
        content_hash = header["content_hash"]
        if isinstance(msg, SubmapMessage):
            return self._put_submap(msg, bytes(data), content_hash)
        if isinstance(msg, DoneMessage):
            return self._put_done(msg, content_hash, header.get(SIGNATURE_FIELD))
        return msg, False

    def _put_submap(self, msg: SubmapMessage, data: bytes, content_hash: str) -> tuple[Message, bool]:
        pair = (msg.agent_id, msg.submap_id)
        with self._lock:
            stored = self._hashes.get(pair)
            if stored == content_hash:
                return msg, False
            path = self.submap_path(*pair)
            if stored is not None:
                kept = self._read_submap(path)
                if kept is not None:
                    log.warning("agent %d submap %d arrived again with a different content hash (%s, stored %s); keeping the stored one",
                                msg.agent_id, msg.submap_id, content_hash[:19], stored[:19])
                    return kept[0], False
            if path.exists():  # a stored file that failed validation (when the store was opened, loaded, or just now)
                log.warning("agent %d submap %d: the stored file is corrupt; replacing it with the new arrival (the bad copy is kept as %s)",
                            msg.agent_id, msg.submap_id, _keep_bad_copy(path))
            self._make_agent_dir(path.parent)
            write_atomic(path, data)
            line = {"kind": "submap", "agent": msg.agent_id, "submap": msg.submap_id, "hash": content_hash,
                    "bytes": len(data), "time": round(time.time(), 6)}
            new_file = not self.arrivals_path.exists()
            with open(self.arrivals_path, "a", encoding="utf-8") as f:
                f.write(json.dumps(line, separators=(",", ":")) + "\n")
                f.flush()
                os.fsync(f.fileno())
            if new_file:
                _fsync_dir(self.folder)
            self._hashes[pair] = content_hash
        log.info("stored agent %d submap %d (%d bytes)", msg.agent_id, msg.submap_id, len(data))
        return msg, True

    def _put_done(self, msg: DoneMessage, content_hash: str, signature: str | None) -> tuple[Message, bool]:
        with self._lock:
            stored = self._done.get(msg.agent_id)
            if stored == content_hash:
                return msg, False
            path = self.done_path(msg.agent_id)
            if stored is not None:
                kept = self._read_done(path)
                if kept is not None:
                    log.warning("agent %d sent a different done message (%d submaps, %d frames); keeping the stored one",
                                msg.agent_id, msg.n_submaps, msg.frames)
                    return kept[0], False
            if path.exists():
                log.warning("agent %d: the stored done message is corrupt; replacing it (the bad copy is kept as %s)",
                            msg.agent_id, _keep_bad_copy(path))
            self._make_agent_dir(path.parent)
            record = {"run_id": msg.run_id, "agent_id": msg.agent_id, "n_submaps": msg.n_submaps, "frames": msg.frames,
                      "hash": content_hash, "signature": signature, "time": round(time.time(), 6)}
            write_atomic(path, (json.dumps(record, indent=1) + "\n").encode())
            self._done[msg.agent_id] = content_hash
        log.info("agent %d is done (%d submaps)", msg.agent_id, msg.n_submaps)
        return msg, True

    def _make_agent_dir(self, folder: Path) -> None:
        """Create agent_<i>/ durably: a file fsync'd inside a folder whose own entry is lost in a
        crash is lost too, and the agent drops what the server has acknowledged."""
        if not folder.is_dir():
            folder.mkdir()
            _fsync_dir(self.folder)

    # -- acks ------------------------------------------------------------------------------------
    @staticmethod
    def content_hash(data: bytes) -> str:
        """The content hash in a received message's header (what the agent's ack must name)."""
        return parse_header(data)[0]["content_hash"]

    def stored_hash(self, agent_id: int, submap_id: int) -> str | None:
        """The stored content hash of a submap (submap_id = -1: of the agent's done message), or None."""
        with self._lock:
            if submap_id == DONE_SUBMAP_ID:
                return self._done.get(agent_id)
            return self._hashes.get((agent_id, submap_id))

    def ack_for(self, msg: SubmapMessage | DoneMessage) -> AckMessage:
        """The ack for a message `put` has handled: it names the version the store holds."""
        submap_id = msg.submap_id if isinstance(msg, SubmapMessage) else DONE_SUBMAP_ID
        stored = self.stored_hash(msg.agent_id, submap_id)
        if stored is None:
            raise KeyError(f"agent {msg.agent_id} {msg.kind} {submap_id} is not in the store")
        return AckMessage(msg.run_id, msg.agent_id, submap_id, stored)

    def __len__(self) -> int:
        with self._lock:
            return len(self._hashes)

    # -- reading ---------------------------------------------------------------------------------
    def load(self) -> tuple[list[SubmapMessage], dict[int, DoneMessage]]:
        """Every stored submap (re-validated, signature included, in arrival order) and every done
        message, by agent.

        A file that no longer validates is reported (a warning naming it and the reason, and an
        entry in `self.corrupt`) and skipped, never deleted; it is dropped from the dedup index so
        that the agent's resend can replace it.
        """
        with self._lock:
            self.corrupt = []
            submaps: list[SubmapMessage] = []
            hashes: dict[tuple[int, int], str] = {}
            for path in self._submap_files_in_order():
                read = self._read_submap(path)
                if read is not None:
                    submaps.append(read[0])
                    hashes[(read[0].agent_id, read[0].submap_id)] = read[1]
            done: dict[int, DoneMessage] = {}
            done_hashes: dict[int, str] = {}
            for agent_id, path in self._done_files():
                read = self._read_done(path)
                if read is not None:
                    done[agent_id], done_hashes[agent_id] = read
            self._hashes, self._done = hashes, done_hashes
        return submaps, done

    def _report(self, path: Path, reason: str, detail: str) -> None:
        """Log a stored file that failed validation and list it in `corrupt` (once per path)."""
        log.warning("store: skipping %s (%s): %s", path, reason, detail)
        if all(c.path != path for c in self.corrupt):
            self.corrupt.append(CorruptFile(path, reason))

    def _read_submap(self, path: Path) -> tuple[SubmapMessage, str] | None:
        """(message, content hash) of one stored file, fully re-validated; or report it and None."""
        try:
            data = path.read_bytes()
            header, _ = parse_header(data, self.limits, self.secret)
            msg = decode(data, self.limits, self.secret)
        except OSError as exc:
            self._report(path, "unreadable", exc.strerror or str(exc))
            return None
        except WireError as exc:
            self._report(path, exc.reason, str(exc))
            return None
        if not isinstance(msg, SubmapMessage) or path != self.submap_path(msg.agent_id, msg.submap_id):
            what = f"submap {msg.submap_id}" if isinstance(msg, SubmapMessage) else f"a {msg.kind} message"
            self._report(path, "name_mismatch", f"it holds agent {msg.agent_id} {what}, not what its name says")
            return None
        return msg, header["content_hash"]

    def _read_done(self, path: Path) -> tuple[DoneMessage, str] | None:
        """(message, content hash) of a done.json, re-validated (ranges via the wire codec, fields via
        the stored hash, and the agent's signature when the store has a secret: the message is
        re-encoded from the fields, which reproduces the signed header); or report it and None."""
        reason = "bad_record"
        try:
            rec = json.loads(path.read_text(encoding="utf-8"))
            if not isinstance(rec, dict):
                raise ValueError("not a JSON object")
            fields = (rec.get("run_id"), rec.get("agent_id"), rec.get("n_submaps"), rec.get("frames"))
            if not isinstance(fields[0], str) or not all(isinstance(v, int) and not isinstance(v, bool) for v in fields[1:]):
                raise ValueError("missing or mistyped fields")
            data = encode(DoneMessage(*fields))
            msg = decode(data, self.limits)
            content_hash = parse_header(data)[0]["content_hash"]
            if content_hash != rec.get("hash"):
                reason = "bad_hash"
                raise ValueError("content hash does not match the fields")
            if self.secret is not None:
                signature = rec.get("signature")
                reason = "unsigned" if signature is None else "bad_signature"
                signed = parse_header(encode(DoneMessage(*fields), secret=self.secret))[0][SIGNATURE_FIELD]
                if not isinstance(signature, str) or not hmac.compare_digest(signature, signed):
                    raise ValueError("the agent's signature is missing or does not verify")
            if path != self.done_path(msg.agent_id):
                reason = "name_mismatch"
                raise ValueError(f"it holds agent {msg.agent_id}'s done message")
        except OSError as exc:
            self._report(path, "unreadable", exc.strerror or str(exc))
            return None
        except (ValueError, WireError) as exc:  # json.JSONDecodeError is a ValueError
            self._report(path, exc.reason if isinstance(exc, WireError) else reason, str(exc))
            return None
        assert isinstance(msg, DoneMessage)
        return msg, content_hash

    # -- opening ---------------------------------------------------------------------------------
    def _submap_files(self) -> dict[tuple[int, int], Path]:
        out = {}
        for agent_dir in self.folder.iterdir():
            m = _AGENT_RE.match(agent_dir.name)
            if not m or not agent_dir.is_dir():
                continue
            for path in agent_dir.iterdir():
                s = _SUBMAP_RE.match(path.name)
                if s:
                    out[(int(m.group(1)), int(s.group(1)))] = path
        return out

    def _done_files(self) -> list[tuple[int, Path]]:
        out = []
        for agent_dir in sorted(self.folder.iterdir()):
            m = _AGENT_RE.match(agent_dir.name)
            if m and (agent_dir / "done.json").is_file():
                out.append((int(m.group(1)), agent_dir / "done.json"))
        return out

    def _arrival_pairs(self) -> list[tuple[int, int]]:
        """(agent, submap) of arrivals.jsonl in order of first appearance; bad lines warned about."""
        pairs: list[tuple[int, int]] = []
        seen = set()
        if not self.arrivals_path.exists():
            return pairs
        with open(self.arrivals_path, encoding="utf-8", errors="replace") as f:
            for n, line in enumerate(f, 1):
                if not line.strip():
                    continue
                try:
                    rec = json.loads(line)
                    if rec.get("kind", "submap") != "submap":
                        continue
                    pair = (rec["agent"], rec["submap"])
                    if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in pair):
                        raise ValueError("bad ids")
                except (ValueError, KeyError, AttributeError, TypeError):
                    log.warning("store: %s line %d is not a valid arrival record; skipped", self.arrivals_path, n)
                    continue
                if pair not in seen:
                    seen.add(pair)
                    pairs.append(pair)
        return pairs

    def _submap_files_in_order(self) -> list[Path]:
        """Listed files in arrival order, then files with no arrival line (a crash between the two writes)."""
        files = self._submap_files()
        ordered = [files.pop(pair) for pair in self._arrival_pairs() if pair in files]
        if files:
            log.info("store: %d submap file(s) without an arrival record (placed last): %s", len(files), sorted(files)[:5])
        return ordered + [files[pair] for pair in sorted(files)]

    def _repair_arrivals(self) -> None:
        """Finish a line cut by a crash, so the next append starts on a line of its own; drop temp files."""
        path = self.arrivals_path
        if path.exists() and path.stat().st_size > 0:
            with open(path, "rb+") as f:
                f.seek(-1, os.SEEK_END)
                if f.read(1) != b"\n":
                    f.write(b"\n")
                    f.flush()
                    os.fsync(f.fileno())
        for tmp in self.folder.glob("agent_*/.*.tmp"):
            log.info("store: removing the unfinished write %s", tmp)
            tmp.unlink(missing_ok=True)

    def _index(self) -> None:
        """Dedup index from the files on disk, checking frame and hash (not the tensors: `load` does that)."""
        for pair, path in self._submap_files().items():
            try:
                header, _ = parse_header(path.read_bytes(), self.limits, self.secret)
            except OSError as exc:
                self._report(path, "unreadable", f"{exc.strerror or exc}; a resend will replace it")
                continue
            except WireError as exc:
                self._report(path, exc.reason, f"{exc}; a resend will replace it")
                continue
            if header["kind"] != "submap" or (header["agent_id"], header["submap_id"]) != pair:
                self._report(path, "name_mismatch", "it does not hold the submap its name says; a resend will replace it")
                continue
            self._hashes[pair] = header["content_hash"]
        for agent_id, path in self._done_files():
            read = self._read_done(path)
            if read is not None:
                self._done[agent_id] = read[1]


def _keep_bad_copy(path: Path) -> Path:
    """Move a corrupt stored file aside (replacing an older bad copy) before its replacement is written."""
    bad = path.with_name(path.name + ".corrupt")
    os.replace(path, bad)
    return bad
