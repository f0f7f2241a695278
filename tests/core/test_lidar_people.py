"""Segmentation and tracking on ray-cast scenes with known per-point labels and trajectories."""

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from freecap_core.errors import FrameError, ShapeError
from freecap_core.frames import LidarSweep
from freecap_core.lidar_people import (
    PAIRWISE_FPS_MAX_ELEMENTS,
    LidarPeople,
    PeopleConfig,
    denormalise_points,
    farthest_point_sample,
    fit_ground_plane,
    normalise_points,
    radius_components,
)
from freecap_core.lidar_scan_sim import ScanConfig, body_spheres, posed_people, scan_spheres

GROUND = -1.8


def _static_objects(S):
    """A person-sized pillar (r 0.2 m, 1.9 m tall) and a car-sized blob (4 m long), padded to S spheres.

    Placed where no walker of the tests occludes them while the background is learnt: a static
    object hidden for a large part of the learning window is not recognised as rigid (see
    freecap_core.lidar_people, step 2).
    """
    pillar = np.c_[np.full(10, 5.0), np.full(10, 5.0), np.linspace(GROUND + 0.2, GROUND + 1.7, 10)]
    car = np.c_[np.linspace(9.0, 13.0, 8), np.full(8, 8.0), np.full(8, GROUND + 0.75)]
    c = np.stack([np.resize(pillar, (S, 3)), np.resize(car, (S, 3))])
    r = np.stack([np.full(S, 0.2), np.full(S, 0.75)])
    return c, r


def walking_scene(seed, starts, velocities, seconds=5.0, hz=10.0, beams=32):
    """People walking straight lines past a static pillar and car. Yields (sweep, labels, gt_xy, t)."""
    rng = np.random.default_rng(seed)
    starts, velocities = np.asarray(starts, float), np.asarray(velocities, float)
    n = len(starts)
    heights = rng.uniform(1.55, 1.9, n)
    for k in range(int(seconds * hz)):
        t = k / hz
        xy = starts + velocities * t
        yaw = np.arctan2(velocities[:, 1], velocities[:, 0]) + np.pi / 2  # yaw 0 faces -y
        joints, _, _ = posed_people(rng, n, ground_z_m=GROUND, positions_xy=xy, heights_m=heights, yaw_rad=yaw,
                                    kinds=("walk",))
        c, r = body_spheres(joints, heights)
        sc, sr = _static_objects(c.shape[1])
        pts, lab = scan_spheres(np.concatenate([c, sc]), np.concatenate([r, sr]), ground_z_m=GROUND,
                                config=ScanConfig(beams=beams), rng=rng, full_ground=True)
        # labels: person index, -1 ground, -2 the pillar, -3 the car
        yield LidarSweep("lidar0", t, k, pts), np.where(lab < n, lab, -2 - (lab - n)), xy, t


def _run(scene, cfg=None):
    seg = LidarPeople(cfg or PeopleConfig())
    return seg, [(seg.process(sw), lab, xy, t) for sw, lab, xy, t in scene]


def _id_map(out, n, after_t):
    """Per GT person, the set of track ids whose points are mostly that person's (after after_t)."""
    ids = [set() for _ in range(n)]
    for fr, lab, _, t in out:
        if t < after_t:
            continue
        for tid in fr.track_ids:
            mine = lab[fr.labels == tid]
            vals, cnt = np.unique(mine, return_counts=True)
            if vals[np.argmax(cnt)] >= 0:
                ids[int(vals[np.argmax(cnt)])].add(int(tid))
    return ids


def test_three_walkers_segmented_and_tracked_past_static_objects():
    starts = [(4.0, -4.0), (8.0, 3.0), (12.0, -1.0)]
    vel = [(0.0, 1.2), (0.3, -1.0), (-1.1, 0.2)]
    seg, out = _run(walking_scene(1, starts, vel))
    assert seg.background_ready
    tp = fp = fn = 0
    vel_err = []
    for fr, lab, xy, t in out:
        if t <= 2.05:  # background still being learnt (the sweep at 2.0 s completes it)
            continue
        person = lab >= 0
        found = fr.labels >= 0
        tp += int((person & found).sum())
        fp += int((((lab == -1) | (lab == -3)) & found).sum())  # ground and car points called person
        fn += int((person & ~found).sum())
        # every walker found once; the car never; the person-sized pillar, present when the
        # background was learnt, is kept as a "person" by design (see the module docstring)
        assert fr.num_persons == 4
        assert not np.any(found & (lab == -3))
        pillar_ids = np.unique(fr.labels[lab == -2])
        assert len(pillar_ids) == 1 and pillar_ids[0] >= 0
        d = np.linalg.norm(fr.centroids[:, None, :2] - xy[None], axis=-1)
        # the centroid of the visible (near) side is off the pelvis by up to a body half-depth
        # (~0.15 m) plus the swing of the legs and arms mid-stride: 0.35 m (max seen 0.26 m)
        assert np.all(d.min(axis=0) < 0.35)
        if t > 2.0:  # the tracker's velocities, once settled (alpha-beta), per walker
            vel_err.extend(np.abs(fr.velocities_xy[np.argmin(d, axis=0)] - vel).max(axis=1))
    # the visible side's centroid sways with the gait (~0.1 m); walkers 2 and 3 cross at 3.2 s and
    # the occlusion shifts the centroid for a few sweeps (seen: median 0.07, 95 % 0.24, max 0.99 m/s)
    assert np.median(vel_err) < 0.15 and np.percentile(vel_err, 95) < 0.4, np.percentile(vel_err, [50, 95])
    precision, recall = tp / (tp + fp), tp / (tp + fn)
    # losses are the points within 8 cm of the ground (feet) and dropout-free: > 0.9 both
    assert precision > 0.97 and recall > 0.9, (precision, recall)
    ids = _id_map(out, 3, 2.0)
    assert all(len(s) == 1 for s in ids) and len(set.union(*ids)) == 3, ids  # no id switches


def test_merge_and_split_keep_ids():
    # two people walk towards each other on lines 0.55 m apart: their clusters merge as they pass
    starts = [(7.0, -3.0), (7.55, 3.0)]
    vel = [(0.0, 1.2), (0.0, -1.2)]
    seg, out = _run(walking_scene(2, starts, vel, seconds=5.0))
    merged = [fr for fr, lab, xy, t in out if abs(xy[0, 1] - xy[1, 1]) < 0.3]
    assert merged, "the scene must contain the crossing"
    assert seg.stats["merges_split"] > 0
    ids = _id_map(out, 2, 0.0)
    assert all(len(s) == 1 for s in ids) and ids[0] != ids[1], ids


def test_empty_and_groundless_sweeps_are_counted_not_fatal():
    seg = LidarPeople()
    fr = seg.process(LidarSweep("l", 0.0, 0, np.zeros((0, 4), np.float32)))
    assert fr.num_persons == 0 and seg.stats["empty"] == 1
    sky = np.random.default_rng(3).uniform(1, 5, (50, 4)).astype(np.float32)  # nothing below the sensor
    fr = seg.process(LidarSweep("l", 0.1, 1, sky))
    assert fr.num_persons == 0 and seg.stats["no_ground"] == 1
    with pytest.raises(FrameError):
        seg.process(np.zeros((3, 4)))


def test_ground_plane_tilted_with_clutter():
    rng = np.random.default_rng(4)
    n_true = np.array([0.05, -0.03, 1.0]) / np.linalg.norm([0.05, -0.03, 1.0])
    xy = rng.uniform(-15, 15, (4000, 2))
    z = -(1.5 + n_true[0] * xy[:, 0] + n_true[1] * xy[:, 1]) / n_true[2] + rng.normal(0, 0.01, 4000)
    clutter = rng.uniform([-15, -15, -1.5], [15, 15, 1.0], (2000, 3))
    plane = fit_ground_plane(np.vstack([np.c_[xy, z], clutter]), rng=rng)
    # 1 cm range noise over 4000 points: the least-squares normal is good to ~0.2 deg
    assert np.degrees(np.arccos(plane[:3] @ n_true)) < 0.3
    assert abs(plane[3] - 1.5 * n_true[2] / n_true[2] * 1.0 / 1.0) < 0.02


def test_farthest_point_sampling_and_normalisation_round_trip():
    rng = np.random.default_rng(5)
    big = rng.normal(size=(400, 3))
    small = rng.normal(size=(20, 3)) + 5
    pad = np.zeros((2, 400, 3))
    pad[0], pad[1, :20] = big, small
    idx = farthest_point_sample(pad, np.array([400, 20]), 64)
    assert len(np.unique(idx[0])) == 64  # distinct picks from a large set
    assert set(idx[1].tolist()) == set(range(20))  # small sets cycle through all their points
    # FPS covers the set: every point lies within the largest gap of a random subset of twice the size
    cover = np.linalg.norm(big[:, None] - big[idx[0]][None], axis=-1).min(1).max()
    rand = np.linalg.norm(big[:, None] - big[rng.choice(400, 128, replace=False)][None], axis=-1).min(1).max()
    assert cover < rand
    pts = [rng.normal(size=(100, 3)) + [8.0, -6.0, -1.0], rng.normal(size=(30, 3)) + [-2.0, 3.0, -1.0]]
    norm, cent, yaw = normalise_points(pts, 32)
    np.testing.assert_allclose(cent, [p.mean(0) for p in pts])
    back = denormalise_points(norm, cent, yaw)
    for b, p in zip(back, pts):
        assert np.abs(np.linalg.norm(b[:, None] - p[None], axis=-1).min(1)).max() < 1e-5
    # the sensor (origin) lies towards -x in the normalised frame
    origin = denormalise_points(np.zeros((2, 1, 3)), np.zeros((2, 3)), -yaw)  # rotate the origin direction
    rel = -cent
    c, s = np.cos(-yaw), np.sin(-yaw)
    assert np.all(c * rel[:, 0] - s * rel[:, 1] < 0) and origin.shape == (2, 1, 3)


def _point_graph_components(xy, radius_m):
    """Reference: components of the graph of all point pairs within radius_m (cKDTree.query_pairs)."""
    n = len(xy)
    pairs = cKDTree(xy).query_pairs(radius_m, output_type="ndarray")
    g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n)) if len(pairs) else \
        coo_matrix((n, n))
    return connected_components(g, directed=False)[1]


def test_radius_components_equal_the_point_pair_graph():
    rng = np.random.default_rng(3)
    for trial in range(120):
        n = int(rng.integers(1, 600))
        xy = rng.uniform(0.0, rng.uniform(0.3, 8.0), (n, 2)) + rng.uniform(-40.0, 40.0, 2)
        radius = float(rng.uniform(0.05, 0.6))
        if trial % 3 == 1:  # duplicates and points on a grid exactly one radius apart
            radius = 0.25
            xy = np.round(xy / radius) * radius
        elif trial % 3 == 2:  # dense people-like blobs, some nearly touching
            centres = rng.uniform(-3.0, 3.0, (int(rng.integers(1, 8)), 2))
            xy = centres[rng.integers(0, len(centres), n)] + rng.normal(0.0, 0.12, (n, 2))
        np.testing.assert_array_equal(radius_components(xy, radius), _point_graph_components(xy, radius),
                                      err_msg=f"trial {trial}")
    assert radius_components(np.zeros((0, 2)), 0.25).shape == (0,)


def test_farthest_point_sampling_of_a_set_does_not_depend_on_its_batch():
    rng = np.random.default_rng(8)
    sizes = [5, 40, 300, 6000]  # padded together these would be 4 x 6000: sampled in groups of similar size
    pad = np.zeros((len(sizes), max(sizes), 3))
    for i, n in enumerate(sizes):
        pad[i, :n] = rng.normal(size=(n, 3)) * [0.3, 0.2, 0.8]
    together = farthest_point_sample(pad, np.array(sizes), 64)
    for i, n in enumerate(sizes):
        alone = farthest_point_sample(pad[i:i + 1, :n], np.array([n]), 64)
        np.testing.assert_array_equal(together[i], alone[0])
    # a set's own greedy rule, written out one pick at a time for the 300-point set
    pts = pad[2, :300]
    pick = [int(np.argmax(np.linalg.norm(pts - pts.mean(0), axis=1)))]
    mind = np.full(300, np.inf)
    for _ in range(63):
        mind = np.minimum(mind, ((pts - pts[pick[-1]]) ** 2).sum(1))
        mind[pick] = -1.0
        pick.append(int(np.argmax(mind)))
    assert together[2].tolist() == pick


def _fps_one_set(pts, num):
    """Reference: farthest-point sampling of one set, one pick at a time, as documented: start at the point
    farthest from the mean, pick the largest squared distance (x + y + z) to the picks so far, and once every
    point has been picked (after every len(pts)-th pick) start again at the first point."""
    n = len(pts)
    picks = [int(np.argmax(np.linalg.norm(pts - pts.mean(0), axis=1)))]
    mind = np.full(n, np.inf)
    while len(picks) < num:
        if len(picks) % n == 0:
            mind = np.full(n, np.inf)
            picks.append(0)
            continue
        q = pts[picks[-1]]
        mind = np.minimum(mind, (pts[:, 0] - q[0]) ** 2 + (pts[:, 1] - q[1]) ** 2 + (pts[:, 2] - q[2]) ** 2)
        mind[picks[len(picks) - len(picks) % n:]] = -1.0  # this cycle's picks
        picks.append(int(np.argmax(mind)))
    return picks


def test_farthest_point_sampling_equals_the_one_set_rule_for_sets_that_cycle():
    # the batched sampler (scheduled restarts, flat picks) against the rule written out per set: sets smaller
    # than the sample cycle through their points, a set with duplicate points among them, all in one batch
    rng = np.random.default_rng(11)
    sizes = [3, 8, 17, 40, 96, 150]
    sets = [rng.normal(size=(n, 3)) * [0.3, 0.2, 0.8] + rng.uniform(-10, 10, 3) for n in sizes]
    sets[3][[5, 9, 30]] = sets[3][2]  # three copies of one point
    pad = np.zeros((len(sizes), max(sizes), 3))
    for i, p in enumerate(sets):
        pad[i, :len(p)] = p
    together = farthest_point_sample(pad, np.array(sizes), 96)
    for i, p in enumerate(sets):
        assert together[i].tolist() == _fps_one_set(p, 96), f"set of {sizes[i]} points"
        alone = farthest_point_sample(pad[i:i + 1, :len(p)], np.array([len(p)]), 96)
        np.testing.assert_array_equal(together[i], alone[0])


def test_farthest_point_sampling_gives_the_same_picks_from_all_pair_distances_as_pick_by_pick():
    # a group of P sets of at most M points with P M^2 <= PAIRWISE_FPS_MAX_ELEMENTS is sampled from its pair
    # distances computed first, a larger group pick by pick: the same picks, to the index, for sets of every size
    # against the sample (cycling ones, duplicates, the largest that still takes the pairwise path)
    rng = np.random.default_rng(21)
    side = int(np.sqrt(PAIRWISE_FPS_MAX_ELEMENTS))
    sizes = [2, 7, 60, 97, 150, 190, side, side + 1, 400]
    sets = [rng.normal(size=(n, 3)) * [0.3, 0.2, 0.8] + rng.uniform(-15, 15, 3) for n in sizes]
    sets[4][[3, 50, 120]] = sets[4][7]  # copies of one point
    sets[5][100:] = sets[5][:90]  # a set that is half duplicates
    for p in sets:
        alone = farthest_point_sample(p[None], np.array([len(p)]), 96)[0]  # pairwise up to `side` points
        assert alone.tolist() == _fps_one_set(p, 96), f"set of {len(p)} points"
    # the same sets padded into one group far over the bound (pick by pick) and in pairs under it (pairwise)
    pad = np.zeros((len(sets), max(sizes), 3))
    for i, p in enumerate(sets):
        pad[i, :len(p)] = p
    together = farthest_point_sample(pad, np.array(sizes), 96)
    for i in (0, 2, 4):  # (2, 7), (60, 97), (150, 190): 2 x 190^2 is over the bound, so that pair runs pick by pick
        m = max(sizes[i], sizes[i + 1])
        assert (2 * m * m <= PAIRWISE_FPS_MAX_ELEMENTS) == (i < 4)
        pair = farthest_point_sample(pad[i:i + 2, :m], np.array(sizes[i:i + 2]), 96)
        np.testing.assert_array_equal(pair, together[i:i + 2])
    for i, p in enumerate(sets):
        assert together[i].tolist() == _fps_one_set(p, 96), f"set of {len(p)} points, batched"


def test_person_gesturing_in_place_through_startup_is_kept_pillar_is_not():
    # one person stands at (5, 2) the whole time, changing arm gestures every sweep (random
    # "gesture" poses); a walker passes; the pillar at (5, 5) stays with one steady id
    rng = np.random.default_rng(6)
    seg = LidarPeople()
    seen_still = []
    for k in range(40):
        t = k / 10
        xy = np.array([[5.0, 2.0], [9.0, -4.0 + 1.2 * t]])
        j1, _, _ = posed_people(rng, 1, ground_z_m=GROUND, positions_xy=xy[:1], heights_m=[1.75], yaw_rad=[0.3],
                                kinds=("gesture",))
        j2, _, _ = posed_people(rng, 1, ground_z_m=GROUND, positions_xy=xy[1:], heights_m=[1.7],
                                yaw_rad=[np.pi / 2], kinds=("walk",))
        c, r = body_spheres(np.concatenate([j1, j2]), np.array([1.75, 1.7]))
        sc, sr = _static_objects(c.shape[1])
        pts, lab = scan_spheres(np.concatenate([c, sc[:1]]), np.concatenate([r, sr[:1]]), ground_z_m=GROUND,
                                config=ScanConfig(beams=32), rng=rng, full_ground=True)
        fr = seg.process(LidarSweep("l", t, k, pts))
        if t > 2.05:
            found = {int(np.bincount(lab[fr.labels == tid] + 1).argmax()) - 1 for tid in fr.track_ids}
            assert found == {0, 1, 2}, found  # both people, and the pillar (label 2) kept by design
            seen_still.append(int(fr.track_ids[np.argmin(np.linalg.norm(fr.centroids[:, :2] - [5, 2], axis=1))]))
    assert len(set(seen_still)) == 1  # the gesturing person keeps one id


def _standing_person_with_fragment(seed, detached, beams=64, radius_m=0.1, offset_m=0.45):
    """One person standing 7 m out, plus a held object (a ball of ``radius_m`` at 1.2 m height)
    ``offset_m`` beyond the body's side in the sweeps where ``detached[k]`` (the gap between its
    points and the body's, about ``offset_m`` + 0.12 m, is over the 0.25 m cluster radius: a
    separate cluster) and touching it in the others. Yields (sweep, labels): 0 the person, 1 the
    object, -1 the ground."""
    rng = np.random.default_rng(seed)
    xy = np.array([[7.0, 0.0]])
    joints, _, _ = posed_people(rng, 1, ground_z_m=GROUND, positions_xy=xy, heights_m=np.array([1.75]),
                                yaw_rad=np.array([0.0]), kinds=("stand",))
    c, r = body_spheres(joints, np.array([1.75]))
    side = np.abs(joints[0, :, 1]).max() + 0.1  # the body's extent along y, plus the ball's radius
    for k, far in enumerate(detached):
        ball = np.array([7.0, side + (offset_m if far else 0.02), GROUND + 1.2])
        cs = np.concatenate([c, np.resize(ball, c.shape)])
        rs = np.concatenate([r, np.full(r.shape, radius_m)])
        pts, lab = scan_spheres(cs, rs, ground_z_m=GROUND, config=ScanConfig(beams=beams), rng=rng, full_ground=True)
        yield LidarSweep("lidar0", k / 10.0, k, pts), lab


@pytest.mark.parametrize("detached_in", ["every 4th sweep", "sweeps 3-9"])
def test_a_fragment_that_comes_and_goes_does_not_split_its_person(detached_in):
    # a detached fragment starts a track of its own (it passes the shape filter); once it touches
    # the body again, that track must not cut the person in two every sweep nor keep a second id:
    # a young track (every 4th sweep) seeds no split and does not take the person's detection; an
    # established one (7 sweeps apart) is absorbed: its split parts would be under a body apart
    detached = [k % 4 == 1 if detached_in == "every 4th sweep" else 3 <= k <= 9 for k in range(24)]
    seg = LidarPeople(PeopleConfig())
    person_ids, split = set(), 0
    for sweep, lab in _standing_person_with_fragment(3, detached):
        fr = seg.process(sweep)
        body = fr.labels[lab == 0]
        ids, cnt = np.unique(body[body >= 0], return_counts=True)
        split += int(np.sum(cnt >= 0.1 * len(body)) >= 2)
        person_ids.add(int(ids[np.argmax(cnt)]))
    assert seg.stats["tracks_started"] >= 2, "the scene must make the fragment a track of its own at least once"
    assert split == 0 and len(person_ids) == 1, (split, person_ids)


def test_a_hand_a_beam_gap_off_its_body_is_part_of_the_person():
    # a 5 cm ball (a hand) 0.4 m off the body's points: too small to be a person (the shape
    # filter rejects it), near enough to be that person's (PeopleConfig.fragment_attach_m 0.5 m);
    # it used to be dropped
    seg = LidarPeople(PeopleConfig())
    hand_points = 0
    for sweep, lab in _standing_person_with_fragment(4, [True] * 5, radius_m=0.05, offset_m=0.27):
        fr = seg.process(sweep)
        body = fr.labels[lab == 0]
        assert fr.num_persons == 1 and np.all(fr.labels[lab == 1] == np.median(body)), fr.labels[lab == 1]
        hand_points += int((lab == 1).sum())
    assert hand_points >= 5 and seg.stats["fragments_attached"] >= 5


@pytest.mark.parametrize("kwargs, message", [({"fragment_attach_m": -0.1}, "fragment_attach_m"),
                                             ({"min_person_separation_m": float("nan")}, "min_person_separation_m"),
                                             ({"established_hits": 0}, "established_hits"),
                                             ({"ground_hold_ratio": -0.1}, "ground_hold_ratio")])
def test_people_config_rejects_bad_fragment_and_track_settings(kwargs, message):
    with pytest.raises(ShapeError, match=message):
        PeopleConfig(**kwargs)


def _plane_gap_m(p, q, radius_m=15.0):
    """Largest height difference (m) of two ground planes (4,) over a disc of ``radius_m`` about the sensor."""
    a = np.linspace(0, 2 * np.pi, 72, endpoint=False)
    xy = np.r_[np.zeros((1, 2)), radius_m * np.c_[np.cos(a), np.sin(a)]]
    z = [-(xy @ pl[:2] + pl[3]) / pl[2] for pl in (p, q)]
    return float(np.abs(z[0] - z[1]).max())


def _moved(sweep, *, lift_m=0.0, tilt_deg=0.0):
    """The sweep as seen by a sensor raised by lift_m and pitched by tilt_deg (about x)."""
    xyz = sweep.points[:, :3].astype(float)
    c, s = np.cos(np.radians(tilt_deg)), np.sin(np.radians(tilt_deg))
    xyz = xyz @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]]).T - [0.0, 0.0, lift_m]
    return LidarSweep(sweep.sensor_id, sweep.t, sweep.seq, np.c_[xyz, sweep.points[:, 3]].astype(np.float32))


def test_a_held_ground_plane_is_the_plane_ransac_finds():
    scene = list(walking_scene(11, [[-4.0, 3.0], [5.0, -4.0]], [[1.0, 0.0], [-0.5, 1.0]], seconds=1.5))
    seg = LidarPeople()
    for sweep, *_ in scene:
        seg.process(sweep)
        xyz = sweep.points[:, :3].astype(float)
        fresh = fit_ground_plane(xyz[np.hypot(xyz[:, 0], xyz[:, 1]) < seg.config.max_range_m],
                                 rng=np.random.default_rng(sweep.seq))
        # both are least-squares fits to some 3 000 floor returns with 1-2 cm noise
        assert _plane_gap_m(seg.ground, fresh) < 0.01
    assert seg.stats["ground_refits"] == 1  # the floor stays: RANSAC ran on the first sweep only
    every = LidarPeople(PeopleConfig(ground_hold_ratio=1.01))  # above 1: the previous plane never holds
    for sweep, *_ in scene[:4]:
        every.process(sweep)
    assert every.stats["ground_refits"] == 4


@pytest.mark.parametrize("move", [dict(lift_m=0.4), dict(tilt_deg=5.0)], ids=["sensor raised 0.4 m", "tilted 5 deg"])
def test_a_sweep_with_a_new_ground_refits_it(move):
    scene = list(walking_scene(12, [[-4.0, 3.0]], [[1.0, 0.0]], seconds=1.0))
    seg = LidarPeople()
    for sweep, *_ in scene[:5]:
        seg.process(sweep)
    old = seg.ground
    for sweep, *_ in scene[5:]:
        seg.process(_moved(sweep, **move))
    assert seg.stats["ground_refits"] == 2  # the first sweep and the first moved one
    tilt = np.radians(move.get("tilt_deg", 0.0))
    # the floor z = -1.8 seen from the moved sensor: normal R e_z, offset 1.8 + lift
    truth = np.r_[0.0, -np.sin(tilt), np.cos(tilt), 1.8 + move.get("lift_m", 0.0)]
    assert _plane_gap_m(old, truth) > 0.3 and _plane_gap_m(seg.ground, truth) < 0.03



def test_a_person_of_few_points_is_taken_whole_and_the_set_model_answers_as_on_the_sampled_order():
    # normalise_points gives a person of at most num_points points all of them, repeated cyclically, without
    # the sampling; a set model (the shipped one) reads the same answer, to the bit, as from farthest-point
    # sampling's order of the same points
    from freecap_core.lidar_pose import LidarPoseEstimator
    from freecap_core.lidar_scan_sim import ScanConfig, body_spheres, posed_people, scan_spheres

    rng = np.random.default_rng(3)
    j, _, h = posed_people(rng, 1, ground_z_m=-1.6, positions_xy=np.array([[14.0, 2.0]]), heights_m=[1.7])
    c, r = body_spheres(j, h)
    pts, lab = scan_spheres(c, r, ground_z_m=-1.6, config=ScanConfig(beams=16), rng=rng)
    person = pts[(lab == 0) & (pts[:, 2] > -1.6 + 0.08), :3].astype(float)
    est = LidarPoseEstimator()
    n = len(person)
    assert 8 <= n <= est.num_points, n
    norm, cent, yaw = normalise_points([person], est.num_points)
    np.testing.assert_array_equal(norm[0, n:], norm[0, np.arange(n, est.num_points) % n])  # repeated cyclically
    assert len(np.unique(norm[0, :n], axis=0)) == n  # its first n rows: every point once
    # the sampled order of the same normalised points
    idx = farthest_point_sample(norm[:, :n].astype(float), np.array([n]), est.num_points)
    sampled = np.ascontiguousarray(norm[:, :n][0][idx[0]][None])
    for distinct in (None, np.array([n])):
        np.testing.assert_array_equal(est.predict(norm, distinct=distinct)[0], est.predict(sampled, distinct=distinct)[0])


def test_normalise_points_can_sample_every_person_for_a_prefix():
    # take_small_whole=False (the training data's --store-points): every person in farthest-point order, so a prefix
    # of the rows is a farthest-point sample; the default takes a small person's points as they come
    rng = np.random.default_rng(8)
    pts = [rng.normal(size=(40, 3)) + [6.0, 1.0, -1.0], rng.normal(size=(300, 3)) + [9.0, -2.0, -1.0]]
    sampled, cent, yaw = normalise_points(pts, 64, take_small_whole=False)
    whole, cent2, yaw2 = normalise_points(pts, 64)
    np.testing.assert_array_equal(cent, cent2)
    np.testing.assert_array_equal(sampled[1], whole[1])  # a person over 64 points is sampled either way
    pad = np.zeros((1, 40, 3))
    pad[0] = pts[0]
    idx = farthest_point_sample(pad, np.array([40]), 64)[0]
    # the rows are the person's points in farthest-point order
    np.testing.assert_allclose(denormalise_points(sampled[:1], cent[:1], yaw[:1])[0], pts[0][idx], atol=1e-5)
    assert not np.array_equal(sampled[0, :40], whole[0, :40])  # another order ...
    np.testing.assert_array_equal(np.unique(sampled[0, :40], axis=0), np.unique(whole[0, :40], axis=0))  # ... same set
