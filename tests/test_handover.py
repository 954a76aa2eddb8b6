"""Handover discovery on synthetic pairs: clustering, outliers, selection, pairing, splits."""

import numpy as np
import pytest

from relay.handover import (
    CoDetectionPairer,
    HandoverError,
    HandoverSettings,
    clearance_map,
    cluster_pairs,
    edges_between,
    find_clusters,
    fit_homography,
    invert_homography,
    map_point,
    pairs_by_cameras,
    sample_clearance,
)
from relay.messages import CoDetection, Detection
from relay.virtual import VirtualConfigError, parse_virtual

W, H = 640, 480
MS = 1_000_000


def walk_pairs(rng, centre, n, to_b, spread=40.0, noise=1.0):
    """Pairs of a robot wandering around ``centre`` in a; ``to_b`` maps a pixels to b."""
    pa = centre + rng.uniform(-spread, spread, (n, 2))
    pb = to_b(pa) + rng.normal(0, noise, (n, 2))
    return np.c_[pa, pb]


def open_mask():
    mask = np.full((H, W), 255, np.uint8)
    mask[:, :30] = 0  # a wall on the left
    return mask


def test_clearance_counts_obstacles_and_the_border_less_the_robot():
    clear = clearance_map(open_mask())
    at = np.array([[30.0, 240.0], [300.0, 0.0], [335.0, 240.0], [335.0, 100.0]])
    # next to the wall; next to the top border; the centre (limited by top and bottom)
    assert sample_clearance(clear, at[:3]) == pytest.approx([1.0, 0.5, 240.0], abs=1.0)
    # a robot reaching 30 px from its centre is wholly in view only 30 px inside
    assert sample_clearance(clear, at[3:], np.array([30.0]))[0] == pytest.approx(70.5)
    assert sample_clearance(clear, np.array([[700.0, 10.0]]))[0] == 0.0  # off the image
    assert np.isnan(sample_clearance(None, at)).all()  # no mask: unknown
    with pytest.raises(HandoverError):
        clearance_map(np.zeros((0, 4), np.uint8))


def test_two_separate_overlaps_between_one_pair_of_cameras_give_two_clusters():
    rng = np.random.default_rng(1)
    door1 = walk_pairs(rng, np.array([120.0, 120.0]), 300, lambda p: p + np.array([300.0, 60.0]))
    door2 = walk_pairs(rng, np.array([480.0, 380.0]), 150, lambda p: p * 0.5 + [10.0, 5.0])
    pairs = np.r_[door1, door2]
    labels, _core = cluster_pairs(pairs)
    assert np.bincount(labels[labels >= 0]).tolist() == [300, 150]
    assert (labels[:300] == 0).all() and (labels[300:] == 1).all()
    clear = clearance_map(open_mask())
    clusters = find_clusters("a", "b", pairs, clear, clear)
    assert [c.support for c in clusters] == [300, 150]
    for c, (ua, va) in zip(clusters, ((120, 120), (480, 380)), strict=True):
        assert abs(c.pixel_a[0] - ua) <= 40 and abs(c.pixel_a[1] - va) <= 40


def test_outliers_are_dropped_and_never_chosen():
    rng = np.random.default_rng(2)
    good = walk_pairs(rng, np.array([320.0, 240.0]), 400, lambda p: p[:, ::-1] * 0.8)
    # detector outliers: a false box in one camera while the robot is elsewhere
    outliers = np.c_[rng.uniform(0, W, (25, 2)), rng.uniform(0, H, (25, 2))]
    outliers[:10, :2] = good[:10, :2]  # right pixel in a, wrong pixel in b
    pairs = np.r_[good, outliers]
    labels, _core = cluster_pairs(pairs)
    assert (labels[:400] == 0).all()
    assert (labels[400:] == -1).all()
    clusters = find_clusters("a", "b", pairs, clearance_map(open_mask()),
                             clearance_map(open_mask()))
    assert len(clusters) == 1 and clusters[0].support == 400
    pa, pb = np.array(clusters[0].pixel_a), np.array(clusters[0].pixel_b)
    assert np.linalg.norm(pb - pa[::-1] * 0.8) < 3.0  # a consistent identity, not an outlier


@pytest.mark.parametrize("share", [1.0, 0.5])
def test_selection_takes_the_most_central_pair_with_enough_min_clearance_of_the_two(share):
    rng = np.random.default_rng(3)
    # a strip of pairs along u in a (v = 240); in b the same strip mirrored
    ua = np.linspace(100, 540, 221)
    pa = np.c_[ua, np.full_like(ua, 240.0)]
    pb = np.c_[W - 1 - ua, np.full_like(ua, 240.0)]
    pairs = np.c_[pa, pb] + rng.normal(0, 0.2, (221, 4))
    mask_a = np.full((H, W), 255, np.uint8)
    mask_a[:, 450:] = 0  # a: obstacle on the right -> best a is left of 450
    mask_b = np.full((H, W), 255, np.uint8)
    mask_b[:, :300] = 0  # b: obstacle on its left, i.e. for a's u > 339
    clusters = find_clusters("a", "b", pairs, clearance_map(mask_a), clearance_map(mask_b),
                             HandoverSettings(clearance_share=share))
    assert len(clusters) == 1
    c = clusters[0]
    # With the image borders as obstacles: clearance_a = min(450 - u, u + 1, 240) and
    # clearance_b = min(340 - u, u + 1, 240); their min peaks at u ~ 170 with 170 px.
    def score(u):
        return min(450 - u, u + 1, 240, 340 - u)
    best = max(score(u) for u in ua)
    if share == 1.0:  # the best clearance itself
        assert c.score == pytest.approx(best, abs=3)
        assert 160 <= c.pixel_a[0] <= 180
    else:  # half of it (85 px, u in [84, 255]), nearest the strip's middle (u = 320)
        assert c.score == pytest.approx(share * best, abs=3)
        assert 249 <= c.pixel_a[0] <= 257
    u = c.pixel_a[0]
    assert c.clearance_a == pytest.approx(min(450 - u, u + 1, 240), abs=1.5)


def test_edges_in_both_directions_with_support_clearance_and_cluster_pixels():
    rng = np.random.default_rng(4)
    pairs = walk_pairs(rng, np.array([300.0, 300.0]), 500, lambda p: p - [200.0, 100.0])
    clear = clearance_map(open_mask())
    edges, clusters = edges_between("7", "8", pairs, clear, clear,
                                    HandoverSettings(max_cluster_pixels=50))
    ab, ba = edges
    assert (ab.src, ab.dst, ba.src, ba.dst) == ("7", "8", "8", "7")
    assert ab.src_px == ba.dst_px and ab.dst_px == ba.src_px
    assert ab.support == ba.support == 500 == clusters[0].support
    assert ab.clearance_px == clusters[0].clearance_a > 0
    assert ab.dst_clearance_px == ba.clearance_px == clusters[0].clearance_b
    assert len(ab.cluster_px) == 50 and len(ba.cluster_px) == 50
    assert all(np.hypot(u - 300, v - 300) < 60 for u, v in ab.cluster_px)


# A floor seen by two cameras: b sees a's image through a perspective map.
TRUE_H = np.array([[0.9, -0.2, 40.0], [0.1, 1.3, -60.0], [2e-4, 8e-4, 1.0]])


def through(h, p):
    q = np.c_[p, np.ones(len(p))] @ h.T
    return q[:, :2] / q[:, 2:]


def test_the_homography_of_an_overlap_extrapolates_to_far_targets():
    """Fitted on noisy pairs (1 px) of a 80 px wide overlap with 10 % wild pairs, it maps a
    point 250 px beyond the overlap to within a few px (an aim, not a target: the error
    grows with the distance from the pairs); its inverse maps it back."""
    rng = np.random.default_rng(7)
    pairs = walk_pairs(rng, np.array([300.0, 250.0]), 300, lambda p: through(TRUE_H, p))
    wild = rng.choice(len(pairs), 30, replace=False)
    pairs[wild, 2:] = rng.uniform(0, 480, (30, 2))
    h = fit_homography(pairs[:, :2], pairs[:, 2:])
    assert len(h) == 9
    far = (550.0, 300.0)
    want = through(TRUE_H, np.array([far]))[0]
    assert np.hypot(*(np.array(map_point(h, far)) - want)) < 8.0
    back = map_point(invert_homography(h), map_point(h, far))
    assert np.hypot(back[0] - far[0], back[1] - far[1]) < 1e-6
    # Beyond the horizon of the map (w <= 0 at v = -1250 - 0.25 u) there is no image point.
    assert map_point(h, (0.0, -3000.0)) is None
    # The sign tells the side of the horizon: the same matrix negated sees nothing there.
    assert map_point(tuple(-x for x in h), far) is None


def test_pairs_that_do_not_determine_a_homography_give_none():
    rng = np.random.default_rng(8)
    line = np.c_[np.linspace(100, 300, 40), np.full(40, 200.0)]  # a robot driving straight
    assert fit_homography(line, through(TRUE_H, line)) == ()
    few = rng.uniform(100, 300, (8, 2))
    assert fit_homography(few, through(TRUE_H, few)) == ()
    noise = rng.uniform(100, 300, (60, 2))
    assert fit_homography(noise, rng.uniform(0, 400, (60, 2))) == ()  # no consistent map
    assert map_point((), (1.0, 2.0)) is None and invert_homography(()) == ()
    assert invert_homography((0.0,) * 9) == ()


def test_edges_carry_the_overlap_homography_both_ways():
    rng = np.random.default_rng(9)
    pairs = walk_pairs(rng, np.array([300.0, 300.0]), 400, lambda p: through(TRUE_H, p))
    clear = clearance_map(open_mask())
    (ab, ba), _ = edges_between("7", "8", pairs, clear, clear)
    assert len(ab.homography) == 9 and len(ba.homography) == 9
    point = (320.0, 310.0)
    there = map_point(ab.homography, point)
    assert np.hypot(*(np.array(there) - through(TRUE_H, np.array([point]))[0])) < 2.0
    back = map_point(ba.homography, there)
    assert np.hypot(back[0] - point[0], back[1] - point[1]) < 1e-6


def test_minimum_support_and_bad_input():
    rng = np.random.default_rng(5)
    few = walk_pairs(rng, np.array([300.0, 300.0]), 8, lambda p: p, spread=5)
    assert edges_between("a", "b", few)[0] == []
    assert edges_between("a", "b", few, settings=HandoverSettings(min_support=5))[0]
    assert edges_between("a", "b", np.zeros((0, 4)))[0] == []
    with pytest.raises(HandoverError, match="N, 4"):
        edges_between("a", "b", np.zeros((3, 3)))
    with pytest.raises(HandoverError, match="finite"):
        edges_between("a", "b", np.full((3, 4), np.nan))
    with pytest.raises(HandoverError, match="two different"):
        edges_between("a", "a", few)
    with pytest.raises(ValueError, match="eps_px"):
        HandoverSettings(eps_px=0)
    for share in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="clearance_share"):
            HandoverSettings(clearance_share=share)


def test_without_masks_the_most_central_pair_is_chosen():
    rng = np.random.default_rng(6)
    pairs = walk_pairs(rng, np.array([300.0, 200.0]), 400, lambda p: p + 10)
    (c,) = find_clusters("a", "b", pairs)
    assert c.score == np.inf  # neither camera has a mask to be held to
    assert np.hypot(c.pixel_a[0] - 300, c.pixel_a[1] - 200) < 10
    ab, _ba = c.edges()
    assert ab.clearance_px == 0.0 and ab.dst_clearance_px == 0.0  # unknown


def test_pairs_by_cameras_orders_the_cameras_and_swaps_pixels():
    def co(a, b, pa, pb, ea, eb):
        return CoDetection(0, a, b, 0, 0, pa, pb, extent_a=ea, extent_b=eb)
    grouped = pairs_by_cameras([co("8", "7", (1, 2), (3, 4), 9, 8),
                                co("7", "8", (5, 6), (7, 8), 1, 2)])
    assert list(grouped) == [("7", "8")]
    assert grouped[("7", "8")].tolist() == [[3, 4, 1, 2, 8, 9], [5, 6, 7, 8, 1, 2]]


def test_a_view_that_only_sees_the_robot_cut_by_its_border_gives_no_edge():
    rng = np.random.default_rng(8)
    # In b the robot (reaching 40 px) is only ever seen with its centre within 25 px of
    # the top border: never wholly in view, so no handover point there is any good.
    pa = np.array([300.0, 240.0]) + rng.uniform(-40, 40, (200, 2))
    pb = np.c_[pa[:, 0], rng.uniform(0, 25, 200)]
    rows = np.c_[pa, pb, np.full(200, 30.0), np.full(200, 40.0)]
    clear = clearance_map(open_mask())
    edges, clusters = edges_between("a", "b", rows, clear, clear)
    assert len(clusters) == 1 and clusters[0].score < 0 and edges == []
    rows[:, 3] += 100.0  # the same walk seen further inside b: edges
    assert len(edges_between("a", "b", rows, clear, clear)[0]) == 2


def det(cam, stamp_ms, center=None, seq=0, score=0.9):
    if center is None:
        return Detection(cam=cam, seq=seq, stamp_ns=stamp_ms * MS, seen=False)
    return Detection(cam=cam, seq=seq, stamp_ns=stamp_ms * MS, seen=True,
                     bbox=(center[0] - 5, center[1] - 5, center[0] + 5, center[1] + 5),
                     center=center, heading=0.0, score=score)


def test_pairer_matches_unsynchronised_frames_within_the_tolerance():
    p = CoDetectionPairer(tolerance_ns=40 * MS)
    assert p.add(det("8", 1000, (10.0, 20.0), seq=1)) == []
    (pair,) = p.add(det("7", 1030, (30.0, 40.0), seq=5))  # 30 ms later: same instant
    assert (pair.cam_a, pair.cam_b, pair.seq_a, pair.seq_b) == ("7", "8", 5, 1)
    assert pair.pixel_a == (30.0, 40.0) and pair.pixel_b == (10.0, 20.0)
    assert pair.skew_ns == 30 * MS and pair.stamp_ns == 1030 * MS
    assert pair.extent_a == pair.extent_b == 5.0  # 10 px boxes around the centres
    assert p.add(det("8", 1100, (11.0, 21.0), seq=2)) == []  # 70 ms after 7's: too far
    (pair,) = p.add(det("7", 1120, (31.0, 41.0), seq=6))
    assert (pair.seq_a, pair.seq_b) == (6, 2)


def test_pairer_forgets_a_camera_that_lost_the_robot_and_ignores_stale_and_weak():
    p = CoDetectionPairer(tolerance_ns=50 * MS, min_score=0.5)
    p.add(det("3", 1000, (10.0, 10.0)))
    p.add(det("3", 1010))  # camera 3 no longer sees it
    assert p.add(det("4", 1020, (5.0, 5.0))) == []
    p.add(det("3", 1030, (12.0, 12.0), score=0.2))  # too weak to count
    assert p.add(det("4", 1040, (6.0, 6.0))) == []
    assert p.add(det("4", 900, (6.0, 6.0))) == [] and p.stale == 1
    p.add(det("3", 1050, (13.0, 13.0)))
    assert len(p.add(det("4", 1060, (7.0, 7.0)))) == 1


SPLIT = {"cameras": {"5": [{"id": "5a", "polygon": [[0, 0], [320, 0], [320, 479], [0, 479]]},
                           {"id": "5b", "polygon": [[320, 0], [639, 0], [639, 479],
                                                    [320, 479]]}]}}


def test_pairer_maps_a_split_camera_into_its_virtual_cameras():
    p = CoDetectionPairer(tolerance_ns=50 * MS, nodes=parse_virtual(SPLIT))
    p.add(det("5", 1000, (100.0, 200.0)))
    (pair,) = p.add(det("6", 1010, (50.0, 50.0)))
    assert (pair.cam_a, pair.cam_b) == ("5a", "6")
    p.add(det("5", 1020, (500.0, 200.0)))  # moved into 5b: 5a is forgotten
    (pair,) = p.add(det("6", 1030, (55.0, 55.0)))
    assert (pair.cam_a, pair.cam_b) == ("5b", "6")


def test_virtual_split_masks_and_interface_edges():
    cfg = parse_virtual(SPLIT)
    mask = np.zeros((H, W), np.uint8)
    mask[200:280, 40:600] = 255  # a corridor across both parts
    mask[100:380, 250:400] = 255  # wider at the crossing
    part_a = cfg.part_mask("5a", mask)
    assert part_a[240, 100] == 255 and part_a[240, 500] == 0
    edges = cfg.interface_edges("5", mask)
    assert sorted((e.src, e.dst) for e in edges) == [("5a", "5b"), ("5b", "5a")]
    e = edges[0]
    assert e.src_px == e.dst_px
    assert abs(e.src_px[0] - 320) <= 1 and abs(e.src_px[1] - 240) <= 2
    assert e.clearance_px == pytest.approx(np.hypot(70, 40), abs=3)  # to the nearest corner
    assert cfg.map("5", 10, 10) == "5a" and cfg.map("6", 10, 10) == "6"
    assert cfg.map("5", 700, 10) is None


@pytest.mark.parametrize("bad, text", [
    ({"cameras": {"5": [{"id": "5a", "polygon": [[0, 0], [1, 1]]},
                        {"id": "5b", "polygon": [[0, 0], [9, 0], [9, 9]]}]}}, "polygon"),
    ({"cameras": {"5": [{"id": "5a", "polygon": [[0, 0], [9, 0], [9, 9]]}]}}, "at least 2"),
    ({"cameras": {"5": [{"id": "5 a", "polygon": [[0, 0], [9, 0], [9, 9]]},
                        {"id": "5b", "polygon": [[0, 0], [9, 0], [9, 9]]}]}}, r"\[0\]\.id"),
    ({"cameras": {"5": [{"id": "6", "polygon": [[0, 0], [9, 0], [9, 9]]},
                        {"id": "6", "polygon": [[0, 0], [9, 0], [9, 9]]}]}}, "already"),
    ({"cams": {}}, "unknown field"),
    ({"cameras": {"5": [{"id": "5a", "polygon": [[0, 0], [9, 0], [18, 0]]},
                        {"id": "5b", "polygon": [[0, 0], [9, 0], [9, 9]]}]}}, "no area"),
])
def test_virtual_config_errors_name_the_field(bad, text):
    with pytest.raises(VirtualConfigError, match=text):
        parse_virtual(bad)


def test_the_extent_is_the_farthest_reach_of_the_box_from_the_centre():
    p = CoDetectionPairer(tolerance_ns=50 * MS)
    mast_up = Detection(cam="3", seq=0, stamp_ns=1000 * MS, seen=True, bbox=(90, 50, 110, 125),
                        center=(100.0, 120.0), heading=0.0, score=0.9)
    p.add(mast_up)
    (pair,) = p.add(det("4", 1010, (10.0, 10.0)))
    assert pair.cam_a == "3" and pair.extent_a == 70.0  # 120 - 50 up, not half of 75
