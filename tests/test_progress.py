"""Progress lines off a terminal: the throttle (with an injected clock, so nothing waits), the line
formats, and a tiny agent run that prints them to a non-terminal stream."""

import io
import json

import numpy as np
import pytest

from cokoslam.progress import LINE_INTERVAL_S, LineReporter, format_duration, is_terminal, rate_and_eta


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class TtyBuffer(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_first_line_at_once_then_at_most_one_per_interval():
    clock, out = FakeClock(), io.StringIO()
    rep = LineReporter(out, interval_s=5.0, clock=clock)
    written = []
    for step in range(21):  # 0.0, 0.5, ..., 10.0 s
        clock.t = 100.0 + 0.5 * step
        written.append(rep.report("agent 0", f"step {step}"))
    assert [i for i, w in enumerate(written) if w] == [0, 10, 20]  # t = 0, 5, 10 s
    assert out.getvalue() == "agent 0: step 0\nagent 0: step 10\nagent 0: step 20\n"


def test_keys_are_throttled_apart_and_a_final_line_always_passes():
    clock, out = FakeClock(), io.StringIO()
    rep = LineReporter(out, interval_s=5.0, clock=clock)
    assert rep.report("agent 0", "a") and rep.report("agent 1", "b")  # each key has its own budget
    clock.t += 1.0
    assert not rep.report("agent 0", "c")
    assert rep.report("agent 0", "last", final=True)
    clock.t += 4.5  # 4.5 s after the final line: still throttled from it
    assert not rep.report("agent 0", "d")
    assert rep.report("agent 1", "e")  # 5.5 s after agent 1's first
    assert out.getvalue().splitlines() == ["agent 0: a", "agent 1: b", "agent 0: last", "agent 1: e"]


def test_an_unchanged_line_waits_for_the_repeat_interval():
    clock, out = FakeClock(), io.StringIO()
    rep = LineReporter(out, interval_s=5.0, repeat_s=60.0, clock=clock)
    assert rep.report("server", "waiting")
    clock.t += 10.0
    assert not rep.report("server", "waiting")  # due, but says nothing new
    assert rep.report("server", "registering")  # new text: at once
    clock.t += 59.0
    assert not rep.report("server", "registering")
    clock.t += 1.0
    assert rep.report("server", "registering")  # a sign of life after 60 s
    assert rep.report("server", "registering", final=True)  # a final line always
    assert out.getvalue().splitlines() == ["server: waiting", "server: registering", "server: registering", "server: registering"]


def test_lazy_text_is_built_only_when_written():
    clock, out = FakeClock(), io.StringIO()
    rep = LineReporter(out, interval_s=5.0, clock=clock)
    calls = []
    make = lambda: calls.append(1) or "x"  # noqa: E731
    rep.report("k", make)
    rep.report("k", make)
    assert calls == [1] and rep.due("k") is False
    clock.t += LINE_INTERVAL_S
    assert rep.due("k")


def test_default_stream_is_stderr_at_write_time(capsys):
    LineReporter().report("server", "hello")
    assert capsys.readouterr().err == "server: hello\n"


def test_bad_interval():
    with pytest.raises(ValueError):
        LineReporter(interval_s=-1)
    with pytest.raises(ValueError):
        LineReporter(repeat_s=-1)


def test_is_terminal():
    assert not is_terminal(io.StringIO())
    assert not is_terminal(None)
    assert is_terminal(TtyBuffer())
    closed = io.StringIO()
    closed.close()
    assert not is_terminal(closed)


def test_format_duration_and_eta():
    assert [format_duration(s) for s in (0, 42.4, 99, 3599, 7500)] == ["0s", "42s", "1m39s", "59m59s", "2h05m"]
    assert format_duration(None) == format_duration(float("nan")) == format_duration(float("inf")) == "?"
    assert rate_and_eta(0, 300, 10.0) == (None, None)
    rate, eta = rate_and_eta(120, 300, 100.0)
    assert rate == pytest.approx(1.2) and eta == pytest.approx(150.0)


def test_agent_and_server_lines():
    from cokoslam.agent.run import agent_line
    from cokoslam.server.node import ServerState, final_server_line, server_line

    line = agent_line({"agent": 0, "frame": 120, "frames": 300, "keyframes": 14, "submap": 3, "submaps": 4, "submaps_sent": 3,
                       "gaussians": 51234, "seconds": 99.0, "fps": 1.2121, "eta_s": 148.5})
    assert line == "frame 120/300 (40%), 14 keyframes, 4 submaps (3 sent), 51234 G, 1.21 frame/s, 1m39s, ETA 2m28s"
    assert agent_line({}).startswith("frame 0/0, 0 keyframes")  # a partial status file does not break the launcher
    done = agent_line({"frame": 300, "frames": 300, "first_frame": 0, "keyframes": 52, "submaps": 5, "submaps_sent": 5,
                       "seconds": 250.0, "fps": 1.2, "eta_s": 0.0, "done": True})
    assert done == "done, 300 frames, 52 keyframes, 5 submaps (5 sent), 1.20 frame/s in 4m10s"

    state = ServerState()
    state.submaps = {0: {0, 1, 2, 3}, 1: {0, 1, 2}}
    state.registered, state.loops_proposed, state.loops_accepted, state.merged_agents = 6, 5, 2, [0, 1]
    state.rejected = {"bad_checksum": 1}
    text = server_line(state.as_dict())
    assert text == ("waiting, submaps received 7 (agent 0: 4, agent 1: 3), registered 6, loops 2 accepted / 3 rejected, "
                    "merged agents [0, 1], 1 bad messages, 0 duplicates")
    summary = {"merged_agents": [0, 1], "unmerged_agents": [], "loops_proposed": 5, "loops_accepted": 2, "gaussians": {"refined": 9000}}
    assert final_server_line(summary, 250) == ("finished, merged agents [0, 1], unmerged [], loops 2 accepted / 3 rejected, "
                                               "9000 Gaussians in the map, 4m10s")


def _constant_descriptor(rgb, key=None):
    """A stand-in for DINOv2 (this test is about the loop's output, not keyframing)."""
    v = np.zeros(384, np.float32)
    v[0] = 1.0
    return v


def _tiny_agent(tiny_scene, tmp_path, stream):
    from cokoslam.agent.run import load_configured_dataset, run_agent
    from cokoslam.config import load_config

    cfg = load_config("synthetic", [f"dataset.path={tiny_scene}", "dataset.resize=null", "agents=[0]", "dataset.frame_limit=5",
                                    "mapping.new_submap_iterations=5", "mapping.iterations=2", "compaction.enabled=false"])
    seq = load_configured_dataset(cfg).agents[0]
    return run_agent(cfg, seq, 0, tmp_path, "progress-test", progress=True, descriptor=_constant_descriptor,
                     status_path=tmp_path / "status.json", progress_stream=stream)


def test_agent_loop_prints_lines_off_a_terminal(tiny_scene, tmp_path):
    out = io.StringIO()
    result, _, _ = _tiny_agent(tiny_scene, tmp_path, out)
    lines = out.getvalue().splitlines()
    # The first frame's line at once, a frame line whenever the interval has passed (timing-dependent:
    # any number, usually none), and the final one.
    assert len(lines) >= 2, lines
    assert lines[0].startswith("agent 0: frame 1/5 (20%), ")
    for line in lines[:-1]:
        assert line.startswith("agent 0: frame ") and "keyframes" in line and "submaps" in line, line
        assert " G, " in line and " frame/s, " in line and ", ETA " in line, line
    assert lines[-1].startswith("agent 0: done, 5 frames, ") and f"{result.submaps} submaps ({result.submaps} sent)" in lines[-1]
    status = json.loads((tmp_path / "status.json").read_text())  # what the launcher reads
    assert status["done"] and status["submaps_sent"] == result.submaps and "fps" in status and "eta_s" in status
    assert "\r" not in out.getvalue()  # no bar


def test_agent_loop_keeps_the_bar_on_a_terminal(tiny_scene, tmp_path):
    out = TtyBuffer()
    _tiny_agent(tiny_scene, tmp_path, out)
    text = out.getvalue()
    assert "\r" in text and "agent 0" in text and "5/5" in text  # tqdm's bar
    assert "agent 0: frame" not in text and "agent 0: done" not in text
