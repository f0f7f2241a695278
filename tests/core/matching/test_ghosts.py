"""ghosts and continuity: a LiDAR track lost a moment ago keeps its committed 2D track's detection (it is not given
to the LiDAR person hidden behind them), and a 2D track that jumps onto another body continues under a new id."""

from __future__ import annotations

import numpy as np
import pytest

from freecap_core.bodypose import PCM_MIRROR
from freecap_core.errors import FrameError
from freecap_core.frames import MAX_TRACK_ID, CameraKeypoints
from freecap_core.matching import MatchingConfig, TrackingConfig
from freecap_core.matching.continuity import SPLIT_ID_BASE, TrackContinuity, held_displacement
from freecap_core.matching.ghosts import LostTracks
from freecap_core.matching.tracking import PAIRS_MAX, PairBook
from freecap_core.matching.types import FrameContext, LidarPeople, WindowRecord
from tests.core.matching.test_image_scale import _run
from tests.fixtures.matching_scenes import hidden_double_scene


def _body(x0: float, rng) -> tuple[np.ndarray, np.ndarray]:
    """A 15-joint 2D body (PCM keypoints (15, 2) px, ~200 px tall) at x0 px, and its weights."""
    x = np.stack([rng.uniform(-30, 30, 15) + x0, np.linspace(100, 300, 15)], -1)
    return x, np.ones(15)


def test_a_track_that_jumps_onto_another_body_continues_under_a_new_id_and_a_swapped_one_does_not():
    rng = np.random.default_rng(0)
    a, w = _body(300.0, rng)
    b, _ = _body(360.0, rng)                      # another body 60 px (0.3 sizes) beside
    cont = TrackContinuity()
    size = np.array([200.0])
    ids = [int(cont.check(k / 30, np.array([7]), (a + k)[None], w[None], size)[0]) for k in range(5)]
    assert ids == [7] * 5                         # 1 px a frame: continuous
    assert held_displacement(a[PCM_MIRROR], w, a, w, 200.0) == 0.0   # left <-> right swapped: the same body
    assert int(cont.check(5 / 30, np.array([7]), a[PCM_MIRROR][None] + 5, w[None], size)[0]) == 7
    new = int(cont.check(6 / 30, np.array([7]), b[None], w[None], size)[0])   # carried onto the other body
    assert new >= SPLIT_ID_BASE and cont.splits == 1
    assert int(cont.check(7 / 30, np.array([7]), b[None] + 1, w[None], size)[0]) == new   # and kept from there
    assert int(cont.check(7 / 30, np.array([-1]), b[None], w[None], size)[0]) == -1       # unusable stays -1


def test_a_split_retires_the_old_id_whose_pair_does_not_come_back_when_the_tracker_reuses_it_after_a_gap():
    # the producer's id 7 is matched to LiDAR person 3, jumps onto another body (split), that body is unseen for
    # longer than the continuity table keeps ids (2 s), and the producer still calls it 7: without retiring, the
    # stale pair 7 -> 3 would give person 3 the committed pair's discount on the other body's detection
    rng = np.random.default_rng(1)
    a, w = _body(300.0, rng)
    b, _ = _body(360.0, rng)
    cont, book = TrackContinuity(), PairBook()
    size = np.array([200.0])
    for k in range(3):
        tid = cont.check(k / 30, np.array([7]), (a + k)[None], w[None], size)
        book.retire(cont.retired)
        book.count([3], tid.tolist(), [0.2])
    assert book.pairs == {7: 3} and cont.retired == []
    new = cont.check(3 / 30, np.array([7]), b[None], w[None], size)
    assert int(new[0]) >= SPLIT_ID_BASE and cont.retired == [7]
    book.retire(cont.retired)
    assert 7 not in book.pairs and 7 not in book.cost and not any(k[1] == 7 for k in book.hits)
    cont.check(3 / 30 + 2.2, np.array([8]), a[None], w[None], size)   # someone else's frame: 7 is forgotten (> 2 s)
    back = cont.check(3 / 30 + 2.5, np.array([7]), b[None], w[None], size)   # after the gap: the tracker's 7 again
    assert int(back[0]) == 7 and 7 not in book.pairs


def test_producer_track_ids_from_the_split_range_up_are_refused_and_the_pair_tables_are_bounded():
    kp = np.full((2, 17, 2), 100.0)
    with pytest.raises(FrameError, match="2\\^40"):
        CameraKeypoints("cam0", 0.0, 0, (640, 480), kp, np.ones((2, 17)), track_ids=np.array([1, MAX_TRACK_ID]))
    CameraKeypoints("cam0", 0.0, 0, (640, 480), kp, np.ones((2, 17)), track_ids=np.array([-1, MAX_TRACK_ID - 1]))
    book = PairBook()
    for tid in range(3 * PAIRS_MAX):              # a camera that never loses tracking, new 2D ids forever
        book.count([tid % 5], [tid], [0.1])
    assert len(book.pairs) <= PAIRS_MAX and len(book.cost) <= PAIRS_MAX and len(book.hits) <= PAIRS_MAX
    last = 3 * PAIRS_MAX - 1
    assert book.pairs[last] == last % 5 and book.cost[last] == 0.1   # the newest kept


def test_a_camera_that_shakes_moves_every_body_alike_and_splits_none():
    rng = np.random.default_rng(1)
    bodies = [_body(x0, rng)[0] for x0 in (200.0, 500.0, 800.0, 1100.0)]
    w = np.ones((4, 15))
    size = np.full(4, 200.0)
    cont = TrackContinuity()
    tids = np.arange(4)
    cont.check(0.0, tids, np.stack(bodies), w, size)
    shake = np.array([55.0, -30.0])                               # 0.31 sizes in one frame: a hand-held camera's jerk
    assert cont.check(1 / 30, tids, np.stack(bodies) + shake, w, size).tolist() == [0, 1, 2, 3]
    moved = np.stack(bodies) + shake
    moved[2] = bodies[1] + shake                                  # track 2 carried onto body 1 in the same frame
    out = cont.check(2 / 30, tids, moved, w, size)
    assert out[2] >= SPLIT_ID_BASE and out[[0, 1, 3]].tolist() == [0, 1, 3]


def _ctx(t: float, lids, tids) -> FrameContext:
    P = len(lids)
    X3 = np.arange(P * 15 * 3, dtype=float).reshape(P, 15, 3)
    rec = WindowRecord(t, np.asarray(tids, np.int64), np.zeros((len(tids), 15, 2)), np.ones((len(tids), 15)),
                       np.full(len(tids), 100.0))
    frame = CameraKeypoints("cam0", t, 0, (640, 480), np.zeros((len(tids), 17, 2)), np.ones((len(tids), 17)))
    return FrameContext(frame, np.eye(3), rec, LidarPeople(np.asarray(lids, np.int64), X3, np.ones((P, 15))))


def test_a_lost_track_is_a_ghost_of_its_committed_detection_until_its_age_runs_out():
    lost = LostTracks(max_age_s=1.0)
    lost.seen(_ctx(0.0, [3, 4], [10, 11]))
    pairs = {10: 3, 11: 4}
    assert lost.candidates(_ctx(0.1, [3, 4], [10, 11]), pairs) is None       # nobody lost
    g = lost.candidates(_ctx(0.5, [4], [11, 10]), pairs)                     # 3 lost, its 2D track 10 in column 1
    assert g is not None
    ids, cols, ages = g
    assert ids.tolist() == [3] and cols.tolist() == [1] and np.allclose(ages, [0.5])
    assert lost.candidates(_ctx(1.2, [4], [11, 10]), pairs) is None          # older than 1 s
    assert lost.candidates(_ctx(0.5, [4], [11, 12]), pairs) is None          # its 2D track gone (or split off)
    lost.seen(_ctx(3.0, [4], [11]))
    assert 3 not in lost._last                                               # forgotten: the table is bounded


def _lost_behind_scene(seed: int, seconds: float = 3.5, behind_m: float = 1.0, lost=(1.5, 2.1)):
    """A static camera with K sees persons 0-4; the LiDAR reports them and person 5, walking ``behind_m`` behind person 0
    on the camera's ray, hidden from the camera by them -- but not person 0 during ``lost``
    (s: lost behind someone seen from where the LiDAR stands). Person 5 has person 1's limbs (another gait phase: a
    pair cost of ~0.1, as the false matches' neighbours). -> (LiDAR frames, camera frames, true person per
    detection (list of (D,)))."""
    return hidden_double_scene(seed, np.arange(6), [0.02] * 6, seconds=seconds, behind_m=behind_m, limbs_of=1,
                               lost_s=lost)


def test_a_person_the_lidar_loses_for_a_moment_is_not_given_to_the_lidar_person_hidden_behind_them():
    # person 0 is reported by the LiDAR but for 0.6 s (1.5-2.1 s); the LiDAR's person 5 walks 1 m behind them on the
    # camera's ray (hidden from the camera). While person 0 is lost, person 5 takes their detection without ghosts;
    # with them the detection stays person 0's ghost's (unmatched), and person 0 takes it back when the LiDAR does
    tally = {0.0: [0, 0], GHOST_S: [0, 0]}  # (frames while person 0 is lost, frames person 5 took their detection)
    for seed in SEEDS:
        out = {}
        for ghost_s in (0.0, GHOST_S):
            lidar, cams, truth = _lost_behind_scene(seed)
            ests = _run(lidar, cams, MatchingConfig(tracking=TrackingConfig(ghost_s=ghost_s)))
            n = {"lost": 0, "taken": 0, "before": 0, "right_before": 0, "after": 0, "right_after": 0, "others": 0,
                 "others_right": 0}
            for e, pid in zip(ests, truth):
                t_l = e.t_lidar
                if e.t < 1.0:
                    continue
                got = {int(d): int(lid) for lid, d in e.matches}
                d0 = int(np.flatnonzero(pid == 0)[0])
                if 1.5 <= t_l < 2.1 - 0.05:     # the LiDAR's interpolation brackets the loss by one sweep
                    if t_l >= 1.6:
                        n["lost"] += 1
                        n["taken"] += got.get(d0, -1) == 5
                elif t_l < 1.45:
                    n["before"] += 1
                    n["right_before"] += got.get(d0, -1) == 0
                elif t_l >= 2.3:
                    n["after"] += 1
                    n["right_after"] += got.get(d0, -1) == 0
                for d in np.flatnonzero(pid != 0):
                    n["others"] += 1
                    n["others_right"] += got.get(int(d), -1) == pid[d]
            out[ghost_s] = n
            tally[ghost_s][0] += n["lost"]
            tally[ghost_s][1] += n["taken"]
        on = out[GHOST_S]
        for k in ("before", "after", "others"):   # ground truth recovered: person 0 before and after, the others
            assert on[f"right_{k}" if k != "others" else "others_right"] >= 0.95 * on[k], (seed, k, out)
    print(tally)
    assert tally[0.0][1] >= 0.3 * tally[0.0][0], tally      # the false match this is about happens without ghosts
    assert tally[GHOST_S][1] <= 0.05 * tally[GHOST_S][0], tally


SEEDS = (0, 1, 2)
GHOST_S = 1.0
