"""Link model: transmission time from the rate, seeded loss, totals; no sleeping unless asked."""

import time

import pytest

from cokoslam.transport.link_model import LinkModel


def test_time_from_rate_and_no_rate():
    link = LinkModel(rate_mbit=8.0)
    delivered, seconds = link.transmit(1_000_000)  # 8 Mbit at 8 Mbit/s
    assert delivered and seconds == pytest.approx(1.0)
    assert LinkModel().transmit(10**9) == (True, 0.0)


def test_does_not_sleep_by_default():
    link = LinkModel(rate_mbit=0.001)
    t = time.perf_counter()
    _, seconds = link.transmit(1_000_000)
    assert seconds > 1000 and time.perf_counter() - t < 0.5
    assert link.as_dict()["seconds"] == pytest.approx(seconds)


def test_realtime_sleeps():
    link = LinkModel(rate_mbit=1.0, realtime=True)
    t = time.perf_counter()
    link.transmit(12_500)  # 0.1 s
    assert time.perf_counter() - t >= 0.09


def test_loss_is_seeded_and_counted():
    a, b = LinkModel(rate_mbit=1.0, loss=0.3, seed=7), LinkModel(rate_mbit=1.0, loss=0.3, seed=7)
    ra = [a.transmit(1000)[0] for _ in range(2000)]
    rb = [b.transmit(1000)[0] for _ in range(2000)]
    assert ra == rb
    d = a.as_dict()
    assert d["attempts"] == 2000 and d["dropped"] == ra.count(False)
    assert 0.25 < d["dropped"] / 2000 < 0.35
    assert d["seconds"] == pytest.approx(2000 * 1000 * 8 / 1e6)  # dropped attempts cost their time too
    assert d["bytes_attempted"] == 2_000_000
    assert LinkModel(loss=0.3, seed=8).transmit(1) is not None


def test_rejects_bad_parameters():
    for kwargs in ({"rate_mbit": 0}, {"rate_mbit": -1}, {"loss": 1.0}, {"loss": -0.1}):
        with pytest.raises(ValueError):
            LinkModel(**kwargs)
    with pytest.raises(ValueError):
        LinkModel().transmit(-1)
