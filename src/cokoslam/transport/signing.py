"""Optional HMAC-SHA256 signatures of wire frames under a shared secret (RELIABILITY.md).

The header then also carries `signature`, the hex HMAC-SHA256 of (8-byte LE length of the canonical
header JSON, the canonical header JSON, the payload), where the canonical header is the received
header without `signature`, re-serialised with sorted keys and no spaces.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import os
import struct
from collections.abc import Mapping
from pathlib import Path

from cokoslam.errors import ConfigError
from cokoslam.transport.limits import WireError, require

log = logging.getLogger(__name__)

SIGNATURE_FIELD = "signature"
_HEX_DIGITS = frozenset("0123456789abcdef")
SECRET_ENV = "COKO_HMAC_SECRET"
MIN_SECRET_BYTES = 16


def _check_secret(secret: bytes) -> None:
    if not isinstance(secret, bytes) or not secret:
        raise ValueError("an HMAC secret must be non-empty bytes")


def frame_signature(header: dict, payload: bytes | memoryview, secret: bytes) -> str:
    """Hex HMAC-SHA256 over the canonical header (without `signature`) and the payload.

    Canonical = re-serialised from the parsed header, so what is verified is exactly what the
    receiver goes on to use (a duplicated JSON key, for instance, cannot smuggle in another value).
    The header length is mixed in first so that header and payload bytes cannot trade places.
    """
    _check_secret(secret)
    unsigned = {k: v for k, v in header.items() if k != SIGNATURE_FIELD}
    canonical = json.dumps(unsigned, sort_keys=True, separators=(",", ":")).encode()
    mac = hmac.new(secret, digestmod=hashlib.sha256)
    mac.update(struct.pack("<Q", len(canonical)))
    mac.update(canonical)
    mac.update(payload)
    return mac.hexdigest()


def verify_signature(header: dict, payload: memoryview, secret: bytes) -> None:
    """WireError `unsigned` or `bad_signature` unless the header's signature matches (constant-time compare)."""
    given = header.get(SIGNATURE_FIELD)
    require(given is not None, "unsigned", "message carries no signature and this receiver requires one")
    # hex digits only: hmac.compare_digest raises TypeError on non-ASCII strings
    require(isinstance(given, str) and len(given) == 64 and all(c in _HEX_DIGITS for c in given), "bad_signature",
             "signature is not 64 lowercase hex digits")
    try:
        expected = frame_signature(header, payload, secret)
    except RecursionError:  # a header nested too deeply to re-serialise
        raise WireError("bad_header", "header is nested too deeply") from None
    require(hmac.compare_digest(given, expected), "bad_signature", "signature does not match (wrong secret or altered message)")


def read_secret_file(path: Path | str) -> bytes:
    """The secret in a file: its bytes without surrounding whitespace (a trailing newline is fine)."""
    path = Path(path)
    try:
        secret = path.read_bytes().strip()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the HMAC secret file ({exc.strerror})") from None
    try:
        if os.stat(path).st_mode & 0o077:
            log.warning("%s: the HMAC secret file is readable by other users (chmod 600 it)", path)
    except OSError:
        pass
    return secret


def resolve_secret(secret_file: Path | str | None, environ: Mapping[str, str] = os.environ) -> bytes | None:
    """The HMAC secret to sign and verify with, or None (signatures off).

    The environment variable COKO_HMAC_SECRET (the secret itself) wins over `secret_file`
    (`transport.hmac_secret_file`, a path): an operator can override a run's config without editing
    it, and neither puts the secret into config.yaml. Raises ConfigError for a secret shorter
    than MIN_SECRET_BYTES.
    """
    env_value = environ.get(SECRET_ENV, "")
    if env_value:
        secret, source = env_value.strip().encode(), SECRET_ENV
    elif secret_file is not None:
        secret, source = read_secret_file(secret_file), str(secret_file)
    else:
        return None
    if len(secret) < MIN_SECRET_BYTES:
        raise ConfigError(f"{source}: the HMAC secret is {len(secret)} bytes; use at least {MIN_SECRET_BYTES} (e.g. `openssl rand -hex 32`)")
    log.info("messages are signed and verified with the HMAC secret from %s", source)
    return secret

