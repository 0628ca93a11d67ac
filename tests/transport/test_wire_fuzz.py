"""Fuzzing the wire decoder: random bytes and mutated valid messages of every kind (see
wire_mutators.py) either decode to a valid message or raise WireError, never anything else, each
within a time bound and without allocating more than a few copies of the input (size caps are
enforced before anything is allocated from a declared size). Plus the inputs the fuzzer found
that used to crash the decoder, as plain regression tests. The long run is scripts/fuzz_wire.py.
"""

import importlib.util
import json
import struct
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cokoslam.transport import decoding, wire
from cokoslam.transport.wire import WireError, decode


def _load_mutators():
    spec = importlib.util.spec_from_file_location("_coko_wire_mutators", Path(__file__).with_name("wire_mutators.py"))
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


wm = _load_mutators()
CORPUS = wm.Corpus.build()
TIME_BOUND_S = 2.0  # per input; typical is well under 10 ms, the bound only catches blow-ups
# No example database: it would write .hypothesis/ into the working tree. Failures still print
# the shrunk example and a @reproduce_failure line.
FUZZ = settings(deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


class DrawChooser:
    """Mutator choices drawn by hypothesis, so that a failing case shrinks to a small one."""

    def __init__(self, data) -> None:
        self._data = data

    def int(self, lo: int, hi: int) -> int:
        return self._data.draw(st.integers(lo, hi))

    def bytes(self, n: int) -> bytes:
        return self._data.draw(st.binary(min_size=n, max_size=n))


def check(case) -> str:
    outcome = wm.decode_case(case)  # raises anything but WireError
    assert outcome.seconds < TIME_BOUND_S, f"{case.mutator} on {case.base}: {outcome.seconds:.2f} s"
    bound = wm.memory_bound(len(case.data))
    assert outcome.peak_bytes <= bound, f"{case.mutator} on {case.base}: peak {outcome.peak_bytes} B for {len(case.data)} B of input"
    return outcome.result


@settings(FUZZ, max_examples=1000)
@given(st.binary(max_size=4096))
def test_random_bytes(data):
    assert check(wm.Case("random", "none", data, None)) != "accepted"


@settings(FUZZ, max_examples=500)
@given(st.integers(0, 2**32 - 1), st.binary(max_size=2048), st.booleans())
def test_random_bytes_behind_a_valid_prefix(header_length, body, with_secret):
    data = struct.pack("<4sBI", wire.MAGIC, wire.FRAME_VERSION, header_length) + body
    assert check(wm.Case("random_prefixed", "none", data, wm.SECRET if with_secret else None)) != "accepted"


@settings(FUZZ, max_examples=4000)
@given(st.data())
def test_mutated_messages(data):
    check(wm.make_case(CORPUS, DrawChooser(data)))


def test_every_valid_message_is_accepted_signed_or_not():
    for name, data in CORPUS.plain.items():
        assert check(wm.Case("valid", name, data, None)) == "accepted", name
        assert check(wm.Case("valid", name, CORPUS.signed[name], wm.SECRET)) == "accepted", name
        assert check(wm.Case("valid", name, CORPUS.signed[name], None)) == "accepted", name  # no secret: signature ignored


# ----------------------------------------------------------------------------------------------
# size caps hold before allocation
# ----------------------------------------------------------------------------------------------
def _with_st_header(edit) -> bytes:
    header, payload = wm.unpack(CORPUS.plain["submap_rd"])
    st_header, body = wm.split_safetensors(payload)
    edit(st_header)
    return wm.frame(header, wm.join_safetensors(st_header, body))


@pytest.mark.parametrize(
    "name, data, reasons",
    [
        ("2^40 Gaussians declared", _with_st_header(lambda h: h["gaussians.means"].__setitem__("shape", [2**40, 3])), {"bad_payload"}),
        ("2^20 x 2^20 features declared", _with_st_header(lambda h: h["keyframe_features"].__setitem__("shape", [2**20, 2**20])), {"bad_payload"}),
        ("offsets to 2^62", _with_st_header(lambda h: h["gaussians.f_dc"].__setitem__("data_offsets", [0, 2**62])), {"bad_payload"}),
        ("header length 4 GiB", struct.pack("<4sBI", wire.MAGIC, 1, 2**32 - 1) + b"{}", {"too_large"}),
        ("safetensors header length 2^63", None, {"bad_payload"}),
    ],
)
def test_declared_sizes_are_checked_before_allocation(name, data, reasons):
    if data is None:
        header, payload = wm.unpack(CORPUS.plain["submap_rd"])
        data = wm.frame(header, struct.pack("<Q", 2**63) + payload[8:])
    assert check(wm.Case(name, "submap_rd", data, None)) in reasons


def test_counts_over_the_caps_are_refused_before_the_tensors_are_read(monkeypatch):
    """A message within the byte cap but over a count cap never reaches the tensor loader."""
    def no_load(payload):
        raise AssertionError("tensors loaded for a message over the caps")

    monkeypatch.setattr(decoding, "_load_tensors", no_load)
    with pytest.raises(WireError) as err:
        decode(CORPUS.plain["submap_rd"], wire.WireLimits(max_gaussians=10))
    assert err.value.reason == "too_large"


# ----------------------------------------------------------------------------------------------
# inputs the fuzzer found that crashed the decoder before (each raised something else than WireError)
# ----------------------------------------------------------------------------------------------
def _raw_header(text: bytes, payload: bytes = b"") -> bytes:
    return struct.pack("<4sBI", wire.MAGIC, wire.FRAME_VERSION, len(text)) + text + payload


def reason(data: bytes, secret: bytes | None = None) -> str:
    with pytest.raises(WireError) as err:
        decode(data, secret=secret)
    return err.value.reason


def test_regression_safetensors_metadata_that_is_not_strings():  # was SafetensorError
    assert reason(_with_st_header(lambda h: h.__setitem__("__metadata__", {"a": 1}))) == "bad_payload"
    assert reason(_with_st_header(lambda h: h.__setitem__("__metadata__", [1]))) == "bad_payload"


def test_regression_bytes_after_or_between_tensors():  # was SafetensorError
    header, payload = wm.unpack(CORPUS.plain["submap_rd"])
    assert reason(wm.frame(header, payload + b"\0" * 8)) == "bad_payload"
    st_header, body = wm.split_safetensors(payload)
    for entry in st_header.values():
        if isinstance(entry, dict) and "data_offsets" in entry:
            entry["data_offsets"] = [o + 4 for o in entry["data_offsets"]]
    assert reason(wm.frame(header, wm.join_safetensors(st_header, bytes(4) + body))) == "bad_payload"


def test_regression_integers_too_long_for_python():  # was ValueError (4300-digit limit)
    assert reason(_raw_header(b'{"schema":1,"agent_id":' + b"9" * 5000 + b"}")) == "bad_header"


def test_regression_json_nested_too_deeply():  # was RecursionError
    assert reason(_raw_header(b'{"a":' + b"[" * 20000 + b"]" * 20000 + b"}")) == "bad_header"
    header, payload = wm.unpack(CORPUS.plain["done"])
    header["meta"]["deep"] = json.loads("[" * 500 + "]" * 500)  # parses, but would overflow a repr or the re-serialisation
    assert reason(wm.frame(header, payload)) == "bad_header"


def test_regression_focal_length_integer_beyond_float():  # was OverflowError
    header, payload = wm.unpack(CORPUS.plain["submap_rd"])
    header["meta"]["intrinsics"]["fx"] = 10**400
    assert reason(wm.frame(header, payload)) == "bad_header"


def test_regression_png_with_a_valid_header_and_a_corrupt_body():  # was accepted, then failed in the server's pipeline
    header, payload = wm.unpack(CORPUS.plain["submap_cd"])
    from safetensors.numpy import load, save

    tensors = {k: np.array(v) for k, v in load(payload).items()}
    png = tensors["depth_png"].tobytes()
    tensors["depth_png"] = np.frombuffer(png[:33] + bytes(b ^ 0x5A for b in png[33:]), np.uint8).copy()
    assert reason(wm.frame(header, save(tensors))) == "bad_image"


def test_regression_values_the_server_cannot_use():
    header, payload = wm.unpack(CORPUS.plain["submap_rd"])
    from safetensors.numpy import load, save

    for name, value in (("gaussians.quats", 0.0), ("gaussians.log_scales", 80.0), ("gaussians.means", 1e9)):
        tensors = {k: np.array(v) for k, v in load(payload).items()}
        tensors[name][0] = value
        assert reason(wm.frame(header, save(tensors))) == "bad_value", name


def test_mutations_are_deterministic_for_a_seed():
    """The long-run script's cases are reproducible from their seed."""
    a = wm.make_case(CORPUS, wm.RandomChooser(1234))
    b = wm.make_case(CORPUS, wm.RandomChooser(1234))
    assert a == b and isinstance(a.data, bytes)
