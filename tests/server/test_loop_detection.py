import numpy as np

from cokoslam.server.loop_detection import SubmapDescriptors, detect_loops, percentile_margins


def unit_rows(a):
    a = np.asarray(a, float)
    return a / np.linalg.norm(a, axis=1, keepdims=True)


def cluster(center, n, spread, rng):
    return unit_rows(center + spread * rng.normal(size=(n, len(center))))


def test_percentile_margin_by_hand():
    # S: three keyframes on a circle at 0, 20, 40 degrees; T: one keyframe at 10 degrees.
    ang = np.radians([0, 20, 40])
    S = np.stack([np.cos(ang), np.sin(ang)], 1)
    T = np.array([[np.cos(np.radians(10)), np.sin(np.radians(10))]])
    m = percentile_margins(S, T, p=50)
    # k=0: self sims cos20, cos40 -> median (cos20+cos40)/2; cross cos10.
    expected0 = np.cos(np.radians(10)) - (np.cos(np.radians(20)) + np.cos(np.radians(40))) / 2
    assert np.isclose(m[0], expected0)
    # k=1 (middle): self cos20, cos20 -> cos20; cross cos10 > cos20: positive.
    assert m[1] > 0 and np.isclose(m[1], np.cos(np.radians(10)) - np.cos(np.radians(20)))


def test_vectorised_margins_match_the_per_keyframe_definition():
    rng = np.random.default_rng(7)
    for k_s, k_t, p in [(2, 1, 50), (5, 3, 30), (9, 12, 80), (17, 4, 50)]:
        S, T = unit_rows(rng.normal(size=(k_s, 6))), unit_rows(rng.normal(size=(k_t, 6)))
        plain = [np.percentile([S[k] @ S[j] for j in range(k_s) if j != k], p) for k in range(k_s)]
        expected = [np.percentile([S[k] @ t for t in T], p) - plain[k] for k in range(k_s)]
        np.testing.assert_allclose(percentile_margins(S, T, p), expected, atol=1e-12)
    assert np.isnan(percentile_margins(unit_rows([[1.0, 0.0]]), unit_rows([[0.0, 1.0]]), 50)).all()


def test_detects_the_revisit_not_unrelated_places():
    rng = np.random.default_rng(0)
    d = 32
    place_a, place_b, place_c = (unit_rows(rng.normal(size=(1, d)))[0] for _ in range(3))
    new = SubmapDescriptors(1, 0, cluster(place_a, 6, 0.05, rng))
    stored = [
        SubmapDescriptors(0, 3, cluster(place_a, 8, 0.05, rng)),  # the same place, other agent
        SubmapDescriptors(0, 4, cluster(place_b, 8, 0.05, rng)),
        SubmapDescriptors(0, 5, cluster(place_c, 8, 0.05, rng)),
    ]
    cands = detect_loops(new, stored)
    assert [c.target for c in cands] == [(0, 3)]


def test_skips_adjacent_submaps_of_the_same_agent():
    rng = np.random.default_rng(1)
    place = unit_rows(rng.normal(size=(1, 16)))[0]
    new = SubmapDescriptors(0, 5, cluster(place, 5, 0.05, rng))
    stored = [SubmapDescriptors(0, 4, cluster(place, 5, 0.05, rng)), SubmapDescriptors(0, 2, cluster(place, 5, 0.05, rng))]
    assert [c.target for c in detect_loops(new, stored)] == [(0, 2)]
    assert {c.target for c in detect_loops(new, stored, skip_adjacent=False)} == {(0, 2), (0, 4)}


def test_nearest_rule_threshold():
    a = SubmapDescriptors(1, 0, unit_rows([[1, 0.1, 0]]))
    b = SubmapDescriptors(0, 0, unit_rows([[1, 0.0, 0]]))
    c = SubmapDescriptors(0, 7, unit_rows([[0, 1.0, 0]]))
    assert [x.target for x in detect_loops(a, [b, c], rule="nearest", nearest_min_cos=0.95)] == [(0, 0)]
    assert detect_loops(a, [b, c], rule="nearest", nearest_min_cos=0.999) == []


def test_similarity_ranking_keeps_a_near_duplicate_view_that_the_margin_ranks_last():
    # The new submap spreads its keyframes widely (low self-similarity); only one of its views is
    # a near-duplicate of the true overlap T. Wrong pairs W1..W3 are moderately similar to all of
    # its views, so their percentile margins are larger, but none has a near-duplicate view.
    rng = np.random.default_rng(3)
    d = 64
    base = unit_rows(rng.normal(size=(1, d)))[0]
    views = unit_rows(base + 0.9 * rng.normal(size=(6, d)))
    new = SubmapDescriptors(2, 4, views)
    true = SubmapDescriptors(1, 0, unit_rows(np.vstack([views[0] + 0.01 * rng.normal(size=d), rng.normal(size=(5, d))])))
    wrong = [SubmapDescriptors(0, k, cluster(unit_rows(views.mean(0, keepdims=True))[0], 6, 0.3, rng)) for k in range(3)]
    by_margin = detect_loops(new, [true, *wrong], rank="margin", max_candidates=3)
    by_similarity = detect_loops(new, [true, *wrong], rank="similarity", max_candidates=3)
    assert (1, 0) not in [c.target for c in by_margin]
    assert by_similarity[0].target == (1, 0) and by_similarity[0].score > 0.99
