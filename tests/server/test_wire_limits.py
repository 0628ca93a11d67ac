"""transport.max_message_mb reaches the server's decoder (WireLimits.max_message_bytes)."""

import pytest

from cokoslam.config import load_config
from cokoslam.server.node import wire_limits
from cokoslam.transport.limits import WireLimits
from cokoslam.transport.messages import HeartbeatMessage
from cokoslam.transport.wire import WireError, decode, encode


def test_the_default_is_the_decoders_default():
    assert wire_limits(load_config(None)) == WireLimits()


def test_a_smaller_cap_rejects_larger_messages():
    limits = wire_limits(load_config(None, ["transport.max_message_mb=0.0001"]))
    assert limits.max_message_bytes == 104  # 0.0001 MiB
    data = encode(HeartbeatMessage("run", 0, 1))
    assert len(data) > 104
    decode(data)  # the default cap takes it
    with pytest.raises(WireError):
        decode(data, limits)
