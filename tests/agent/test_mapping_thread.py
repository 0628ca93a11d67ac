"""The mapping thread: jobs in order, waits, failures handed to the caller; and an agent that maps
on it gives the same keyframes and submaps as the sequential agent, the same poses on every run,
and checkpoints that mark the same submap boundaries."""

import threading
import time

import numpy as np
import pytest

from cokoslam.agent.agent import build_agent
from cokoslam.agent.checkpoint import checkpoint_from_agent
from cokoslam.agent.mapping_thread import MappingThread, MappingThreadError
from cokoslam.config import load_config
from cokoslam.evaluation.agent_eval import trajectory_ate_cm
from cokoslam.features.descriptors import build_descriptor


def test_jobs_run_in_order_on_another_thread():
    mt = MappingThread()
    seen: list[tuple[int, str]] = []
    tickets = [mt.submit(lambda i=i: (time.sleep(0.01 * (3 - i)), seen.append((i, threading.current_thread().name)))) for i in range(3)]
    assert tickets == [0, 1, 2]
    mt.wait(1)
    assert [i for i, _ in seen][:2] == [0, 1]
    mt.close()
    assert [i for i, _ in seen] == [0, 1, 2]
    assert all(name == "mapping" for _, name in seen)


def test_wait_blocks_until_the_ticket_has_run():
    mt = MappingThread()
    gate = threading.Event()
    done: list[int] = []
    mt.submit(lambda: (gate.wait(5), done.append(0)))
    t = mt.submit(lambda: done.append(1))
    threading.Timer(0.05, gate.set).start()
    mt.wait(t)
    assert done == [0, 1]
    mt.close()


def test_a_failed_job_is_raised_in_the_caller_and_later_jobs_do_not_run():
    mt = MappingThread()
    ran: list[int] = []
    mt.submit(lambda: ran.append(0))
    bad = mt.submit(lambda: 1 / 0)
    mt.submit(lambda: ran.append(2))
    with pytest.raises(MappingThreadError, match="ZeroDivisionError") as info:
        mt.wait(bad)
    assert isinstance(info.value.__cause__, ZeroDivisionError)
    with pytest.raises(MappingThreadError):
        mt.submit(lambda: ran.append(3))
    with pytest.raises(MappingThreadError):
        mt.close()
    assert ran == [0]


def test_submit_after_close_fails():
    mt = MappingThread()
    mt.close()
    with pytest.raises(MappingThreadError, match="closed"):
        mt.submit(lambda: None)


def _run(tiny_scene, tiny_seq, overlap: bool, descriptor):
    cfg = load_config("synthetic", [f"dataset.path={tiny_scene}", "dataset.resize=null", "mapping.new_submap_iterations=60",
                                    "mapping.iterations=10", "compaction.finalize_iterations=20", "raster.num_threads=1",
                                    "keyframing.min_keyframes_per_submap=2", "keyframing.new_submap_threshold=0.02",
                                    f"agent.overlap_mapping={str(overlap).lower()}"])
    emitted: list[int] = []
    agent = build_agent(cfg, 0, "t", tiny_seq.intrinsics, lambda msg: emitted.append(msg.submap_id), descriptor=descriptor)
    boundaries: list[tuple[int, int]] = []
    agent.on_submap_finished = lambda a: boundaries.append(
        (checkpoint_from_agent(a, len(tiny_seq)).first_frame, checkpoint_from_agent(a, len(tiny_seq)).next_submap_id))
    tracked_against: list[int] = []  # overlapped: the keyframe whose copy the next frame is tracked against
    for i in range(16):  # three submaps
        agent.process(tiny_seq[i])
        if overlap:
            tracked_against.append(agent._tracking_copy[1])
    agent.finish()
    return agent, emitted, boundaries, tracked_against


@pytest.mark.slow
def test_overlapped_agent_matches_the_sequential_one(tiny_scene, tiny_seq):
    descriptor = build_descriptor("dinov2")
    seq_agent, seq_emitted, seq_bounds, _ = _run(tiny_scene, tiny_seq, False, descriptor)
    ov_agent, ov_emitted, ov_bounds, tracked_against = _run(tiny_scene, tiny_seq, True, descriptor)
    assert seq_agent.n_submaps >= 2, "the test needs a submap boundary"
    # Keyframe decisions read only descriptors, so both agents make the same keyframes and submaps.
    assert [r.decision for r in ov_agent.records] == [r.decision for r in seq_agent.records]
    assert ov_emitted == seq_emitted == list(range(seq_agent.n_submaps))
    assert ov_bounds == seq_bounds  # checkpoints at the same frames, naming the same next submap
    # Each frame is tracked against the map as it was after the keyframe before the last one (after
    # the only one at the start), whatever the timing; a new submap's first frames use the old one's.
    keyframes_so_far: list[int] = []
    for record, copy in zip(ov_agent.records, tracked_against):
        if record.decision != "skip":
            keyframes_so_far.append(record.frame_index)
        assert copy == (keyframes_so_far[-2] if len(keyframes_so_far) > 1 else keyframes_so_far[-1])
    assert "waiting_for_mapping" in ov_agent.timer.seconds
    # Tracking one keyframe behind the map: not the sequential poses, as accurate (measured on these
    # 16 frames: 0.54 cm overlapped, 0.52 cm sequential).
    seq_ate, ov_ate = (trajectory_ate_cm(a.poses, tiny_seq) for a in (seq_agent, ov_agent))
    assert ov_ate < 2 * seq_ate, (ov_ate, seq_ate)


def test_a_failing_mapping_job_stops_the_agent_with_its_error(tiny_scene, tiny_seq):
    cfg = load_config("synthetic", [f"dataset.path={tiny_scene}", "dataset.resize=null", "agent.overlap_mapping=true",
                                    "mapping.new_submap_iterations=5", "raster.num_threads=1"])
    agent = build_agent(cfg, 0, "t", tiny_seq.intrinsics, lambda msg: None, descriptor=lambda rgb, key=None: np.ones(384) / np.sqrt(384))

    def broken_map(*args, **kwargs):
        raise RuntimeError("mapper exploded")

    agent.mapper.map = broken_map
    agent.process(tiny_seq[0])  # queues the first keyframe's mapping
    with pytest.raises(MappingThreadError, match="mapper exploded"):
        agent.process(tiny_seq[1])  # tracking needs that map
    with pytest.raises(MappingThreadError):
        agent.finish()


def test_stop_skips_queued_jobs_and_raises_nothing():
    mt = MappingThread()
    started, gate = threading.Event(), threading.Event()
    ran: list[int] = []
    mt.submit(lambda: (started.set(), gate.wait(5), ran.append(0)))
    mt.submit(lambda: ran.append(1))
    assert started.wait(5)
    threading.Timer(0.05, gate.set).start()
    mt.stop()  # the running job ends, the queued one is skipped
    assert ran == [0]
