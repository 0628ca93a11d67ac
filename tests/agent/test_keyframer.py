import numpy as np
import pytest

from cokoslam.agent.keyframer import Keyframer


def unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def feature_keyframer(**kw):
    args = dict(mode="feature", threshold=0.02, new_submap_threshold=0.3, min_keyframes=3, max_keyframes=5, every_n=5, new_submap_every=50)
    args.update(kw)
    return Keyframer(**args)


def run(kf, feats):
    out = []
    for i, f in enumerate(feats):
        d = kf.decide(i, f)
        kf.accept(i, f, d.decision)
        out.append(d.decision)
    return out


def angle_feature(deg):
    """Unit vectors on a circle: cosine distance between angles a, b is 1 - cos(a - b)."""
    r = np.radians(deg)
    return np.array([np.cos(r), np.sin(r), 0.0])


def test_keyframe_when_far_from_every_keyframe():
    kf = feature_keyframer(new_submap_threshold=10.0)  # no new submaps here
    # 1 - cos(10 deg) = 0.0152 < 0.02; 1 - cos(12 deg) = 0.0219 >= 0.02.
    decisions = run(kf, [angle_feature(a) for a in [0, 10, 12, 6, 24]])
    assert decisions == ["new_submap", "skip", "keyframe", "skip", "keyframe"]
    # 6 deg is 6 deg from both 0 and 12: close to a keyframe, so skipped.


def test_new_submap_needs_distance_and_min_keyframes():
    kf = feature_keyframer(threshold=0.02, new_submap_threshold=0.05, min_keyframes=3, max_keyframes=10)
    # Steps of 15 deg: every frame is a keyframe; the anchor distance exceeds 0.05 (~18 deg) at 30 deg,
    # but only from the 3rd keyframe on does a new submap start.
    decisions = run(kf, [angle_feature(15 * i) for i in range(6)])
    assert decisions == ["new_submap", "keyframe", "keyframe", "new_submap", "keyframe", "keyframe"]


def test_upper_bound_forces_new_submap():
    kf = feature_keyframer(threshold=0.02, new_submap_threshold=10.0, min_keyframes=1, max_keyframes=3)
    decisions = run(kf, [angle_feature(15 * i) for i in range(7)])
    assert decisions == ["new_submap", "keyframe", "keyframe", "new_submap", "keyframe", "keyframe", "new_submap"]


def test_baseline_every_n():
    kf = Keyframer("every_n", 0.02, 0.05, 1, 100, every_n=5, new_submap_every=20)
    decisions = run(kf, [None] * 45)
    kfs = [i for i, d in enumerate(decisions) if d != "skip"]
    submaps = [i for i, d in enumerate(decisions) if d == "new_submap"]
    assert submaps == [0, 20, 40]
    assert kfs == [0, 5, 10, 15, 20, 25, 30, 35, 40]


def test_feature_mode_requires_features():
    kf = feature_keyframer()
    kf.accept(0, unit([1, 0, 0]), "new_submap")
    with pytest.raises(ValueError):
        kf.decide(1, None)
