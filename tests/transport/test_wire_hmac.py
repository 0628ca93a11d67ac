"""Optional HMAC signatures on the wire: signed round trips, and a receiver with a secret rejects
unsigned, wrongly signed and tampered messages (reasons `unsigned` / `bad_signature`) before it
parses the payload; a receiver without a secret ignores signatures. Where the secret comes from."""

import importlib.util
import json
import struct
from pathlib import Path

import numpy as np
import pytest

from cokoslam.config import load_config
from cokoslam.config.loader import dump_config
from cokoslam.errors import ConfigError
from cokoslam.transport import decoding, frame, signing, wire
from cokoslam.transport.messages import AckMessage, DoneMessage, HeartbeatMessage, PoseCorrectionMessage
from cokoslam.transport.wire import SECRET_ENV, WireError, decode, encode, resolve_secret


def _load_wire_tests():
    spec = importlib.util.spec_from_file_location("_coko_test_wire_helpers", Path(__file__).with_name("test_wire.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_wire_tests = _load_wire_tests()
SECRET = b"a-shared-secret-of-32-bytes-long"


def messages():
    return [
        _wire_tests.submap("rd"),
        _wire_tests.submap("cd"),
        _wire_tests.submap("pcd"),
        DoneMessage("r", 2, n_submaps=5, frames=300),
        AckMessage("r", 2, 3, "sha256:" + "0" * 64),
        HeartbeatMessage("r", 0, 17, "mapping"),
        PoseCorrectionMessage("r", 1, np.arange(3), np.repeat(np.eye(4)[None], 3, 0), merged=True),
    ]


def reason(data: bytes, secret: bytes | None) -> str:
    with pytest.raises(WireError) as err:
        decode(data, secret=secret)
    return err.value.reason


def test_signed_round_trip_of_every_kind():
    for msg in messages():
        data = encode(msg, secret=SECRET)
        header, _ = _wire_tests.unpack(data)
        assert len(header["signature"]) == 64 and int(header["signature"], 16) >= 0
        out = decode(data, secret=SECRET)
        assert type(out) is type(msg) and out.run_id == msg.run_id and out.agent_id == msg.agent_id
    # signing changes neither the content hash (acks name it) nor the payload
    plain, signed = encode(messages()[0]), encode(messages()[0], secret=SECRET)
    assert _wire_tests.unpack(plain)[0]["content_hash"] == _wire_tests.unpack(signed)[0]["content_hash"]
    assert _wire_tests.unpack(plain)[1] == _wire_tests.unpack(signed)[1]


def test_unsigned_rejected_when_the_receiver_has_a_secret():
    for msg in messages():
        assert reason(encode(msg), SECRET) == "unsigned"


def test_wrong_secret_rejected():
    for msg in messages():
        assert reason(encode(msg, secret=SECRET), b"another-secret-of-32-bytes-long!") == "bad_signature"


def test_tampered_payload_rejected_even_with_a_repaired_hash():
    data = encode(_wire_tests.submap("rd"), secret=SECRET)
    header, payload = _wire_tests.unpack(data)
    flipped = bytearray(payload)
    flipped[-1] ^= 0x01
    # an attacker who knows the format recomputes the content hash; it cannot recompute the signature
    header = dict(header, content_hash=wire.content_hash(header["meta"], bytes(flipped)))
    h = json.dumps(header).encode()
    forged = struct.pack("<4sBI", b"COKO", 1, len(h)) + h + bytes(flipped)
    assert reason(forged, SECRET) == "bad_signature"
    assert decode(forged).mode == "rd"  # without a secret the repaired hash is all there is to check


def test_tampered_header_rejected():
    header, payload = _wire_tests.unpack(encode(_wire_tests.submap("rd"), secret=SECRET))
    for field, value in (("agent_id", 7), ("submap_id", 9), ("run_id", "other"), ("signature", "0" * 64), ("signature", "xyz"),
                         ("signature", "é" * 64), ("signature", 12)):  # é: compare_digest would raise TypeError
        edited = dict(header, **{field: value})
        h = json.dumps(edited).encode()
        assert reason(struct.pack("<4sBI", b"COKO", 1, len(h)) + h + payload, SECRET) == "bad_signature", field
    h = json.dumps(dict(header, signature=None)).encode()
    assert reason(struct.pack("<4sBI", b"COKO", 1, len(h)) + h + payload, SECRET) == "unsigned"  # null counts as absent


def test_signature_is_over_the_canonical_header():
    """Key order and whitespace of the header JSON do not matter; its values do."""
    header, payload = _wire_tests.unpack(encode(_wire_tests.submap("pcd"), secret=SECRET))
    h = json.dumps(dict(reversed(list(header.items()))), indent=3).encode()
    assert decode(struct.pack("<4sBI", b"COKO", 1, len(h)) + h + payload, secret=SECRET).mode == "pcd"


def test_rejected_before_the_payload_is_parsed(monkeypatch):
    unsigned = encode(_wire_tests.submap("rd"))
    wrongly_signed = encode(_wire_tests.submap("rd"), secret=b"x" * 16)

    def must_not_run(*args):
        raise AssertionError("the payload was parsed before the signature was checked")

    monkeypatch.setattr(decoding, "_check_safetensors", must_not_run)
    monkeypatch.setattr(decoding, "_load_tensors", must_not_run)
    monkeypatch.setattr(frame, "content_hash", must_not_run)
    assert reason(unsigned, SECRET) == "unsigned"
    assert reason(wrongly_signed, SECRET) == "bad_signature"


def test_signatures_compared_in_constant_time(monkeypatch):
    calls = []
    real = signing.hmac.compare_digest
    monkeypatch.setattr(signing.hmac, "compare_digest", lambda a, b: calls.append(1) or real(a, b))
    decode(encode(DoneMessage("r", 1, 1, 1), secret=SECRET), secret=SECRET)
    assert calls == [1]


def test_receiver_without_a_secret_ignores_signatures():
    for msg in messages():
        out = decode(encode(msg, secret=SECRET))
        assert type(out) is type(msg)


def test_secret_must_be_bytes():
    with pytest.raises(ValueError):
        encode(DoneMessage("r", 1, 1, 1), secret="a string")
    with pytest.raises(ValueError):
        decode(encode(DoneMessage("r", 1, 1, 1), secret=SECRET), secret=b"")


# ----------------------------------------------------------------------------------------------
# where the secret comes from
# ----------------------------------------------------------------------------------------------
def test_secret_from_file_and_environment(tmp_path):
    path = tmp_path / "coko.secret"
    path.write_text("0123456789abcdef0123456789abcdef\n")  # `openssl rand -hex 16 > coko.secret`
    path.chmod(0o600)
    assert resolve_secret(path, environ={}) == b"0123456789abcdef0123456789abcdef"
    assert resolve_secret(None, environ={}) is None
    # the environment variable wins over the file
    assert resolve_secret(path, environ={SECRET_ENV: "from-the-environment-0123"}) == b"from-the-environment-0123"
    assert resolve_secret(None, environ={SECRET_ENV: "from-the-environment-0123"}) == b"from-the-environment-0123"
    assert resolve_secret(path, environ={SECRET_ENV: ""}) == b"0123456789abcdef0123456789abcdef"  # empty = unset


def test_bad_secrets_are_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="cannot read the HMAC secret file"):
        resolve_secret(tmp_path / "absent", environ={})
    short = tmp_path / "short"
    short.write_text("tiny\n")
    with pytest.raises(ConfigError, match=r"short: the HMAC secret is 4 bytes; use at least 16"):
        resolve_secret(short, environ={})
    with pytest.raises(ConfigError, match=f"{SECRET_ENV}: the HMAC secret is 3 bytes"):
        resolve_secret(None, environ={SECRET_ENV: "abc"})


def test_config_holds_the_path_never_the_secret(tmp_path):
    path = tmp_path / "coko.secret"
    path.write_text("a-secret-that-must-stay-out-of-run-folders")
    cfg = load_config("synthetic", [f"transport.hmac_secret_file={path}"])
    dump_config(cfg, tmp_path / "config.yaml")
    text = (tmp_path / "config.yaml").read_text()
    assert str(path) in text and "a-secret-that-must-stay-out-of-run-folders" not in text
