"""People from LiDAR points: ground, background, clusters, a human-shape filter, stable tracks.

Per sweep (:class:`LidarPeople.process`), all in the LiDAR/world frame (metres, z up, see
docs/conventions.md):

1. **Ground**: the previous sweep's plane is tested first: while the share of the sampled
   candidates within ``ground_threshold_m`` of it stays at least ``ground_hold_ratio`` of that
   share at the last RANSAC fit, it holds and is only refined by least squares on its inliers
   (a counted test, never a clock). Otherwise RANSAC runs over near-horizontal planes below the
   sensor (normals within ``ground_max_tilt_deg`` of +z), refined by least squares on its
   inliers, the previous plane competing with the new hypotheses. Points within
   ``ground_threshold_m`` of the plane, below it, or higher than ``max_height_m`` above it are
   dropped.
2. **Background**: a voxel occupancy model (``background_voxel_m``) learned over the first
   ``background_seconds`` of sweeps; voxels occupied in at least ``background_occupancy`` of
   those sweeps are static background (dilated by one voxel in x/y) and their points are removed
   from then on, except within ``keep_near_track_m`` of the predicted position of a *confirmed*
   track (one matched, after the background was learnt, to a detection made mostly of
   non-background points): a person who walks back to where somebody stood during start-up
   stays visible, while a static person-sized object (a pillar, a coat stand) is removed once
   learnt. People in the scene when learning ends are never learnt: the voxels of every
   human-shaped cluster of the last learning sweep are kept out of the background, so a group
   standing still in a T-pose at start-up stays visible. The price: a static person-sized
   object present then (a pillar, a coat stand) stays a "person" with a steady track id.
3. **Clusters**: connected components of the foreground points' x/y projection with
   neighbourhood ``cluster_radius_m`` (:func:`radius_components`, on a grid of cells). Clustering in the ground
   plane is insensitive to the vertical gaps between beams at long range.
4. **Merges**: a cluster that holds the predicted positions of two or more *established*
   tracks (matched in ``established_hits`` sweeps) is split among them by a few k-means steps
   seeded at the predictions (people walking past each other keep their ids). A young track
   seeds no split: a fragment of a person (an arm or a held object a beam gap off the body)
   that made a track of its own would otherwise cut its person in two every sweep from then on,
   and keep both halves' ids alive. Split parts whose centres come out closer than
   ``min_person_separation_m`` are one person: the younger track is absorbed (ended).
5. **Human-shape filter**: top of the cluster ``min_height_m``..``max_height_m`` above the
   ground, footprint extent ``min_extent_m``..``max_extent_m`` (arms spread included), at least
   ``min_points`` points. Fragments: a cluster that fails it (or has under ``min_points // 2``
   points) and is no larger than ``fragment_max_m`` joins the person whose points come within
   ``fragment_attach_m`` of it -- an arm or a hand a beam gap off the body (held out, or cut off by
   an occluder) is that person's, not dropped (the pose model needs the hands).
6. **Tracking**: constant-velocity alpha-beta tracks in x/y, Hungarian assignment
   (``scipy.optimize.linear_sum_assignment``) gated at ``gate_m``, established tracks first and
   then the young ones on the detections left (a matching cascade: a fragment's track does not
   take its person's detection from the person's own track); unmatched detections start
   new ids; tracks coast ``max_missed`` sweeps before they end. When a cluster splits in two,
   the nearer part keeps the id and the other gets a new one.

Each person comes out as its centroid (mean of its points), its track id and a fixed-size
**normalised point set** (:func:`normalise_points`): ``num_points`` points chosen by
farthest-point sampling (a person of at most ``num_points`` points: all of them, repeated), minus the centroid, rotated about z by ``-yaw`` where ``yaw`` is the
centroid's azimuth seen from the sensor (so the sensor always lies towards -x of the person).
This is the input contract of :mod:`freecap_core.lidar_pose`.

Degenerate cases: an empty sweep, or one with no plausible ground (fewer than 3 points below
the sensor), yields no people and keeps the last ground plane; tracks then coast.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from .errors import FrameError, ShapeError
from .frames import LidarSweep


@dataclass(frozen=True)
class PeopleConfig:
    """Segmentation and tracking settings (metres, seconds, degrees where ``_deg``)."""

    ground_threshold_m: float = 0.08
    ground_max_tilt_deg: float = 12.0
    ransac_iterations: int = 48
    ransac_sample: int = 3000
    #: the previous sweep's ground is kept (least-squares refined, no RANSAC) while the fraction of
    #: the sampled candidates within ``ground_threshold_m`` of it is at least this share of that
    #: fraction at the last RANSAC fit; below it (a new floor, a moved sensor) RANSAC runs again.
    #: 0 keeps the previous plane whenever it has 3 inliers; above 1 runs RANSAC on every sweep
    ground_hold_ratio: float = 0.9
    max_height_m: float = 2.4
    max_range_m: float = 40.0
    background_seconds: float = 2.0
    background_voxel_m: float = 0.2
    background_occupancy: float = 0.6
    keep_near_track_m: float = 0.6
    cluster_radius_m: float = 0.25
    min_points: int = 8
    min_height_m: float = 0.8
    min_extent_m: float = 0.15
    max_extent_m: float = 1.9
    num_points: int = 64
    gate_m: float = 1.2
    max_missed: int = 5
    #: sweeps a track must have been matched in before it seeds a split and is matched before
    #: younger tracks (raise it if fragments of people still split them; a new person merged
    #: with another within that many sweeps of appearing is not split off)
    established_hits: int = 3
    #: two people's ground centres are at least this far apart (a torso's depth, face to face)
    min_person_separation_m: float = 0.35
    #: a non-person cluster at most this big (x/y bounding-box diagonal, an arm) within
    #: ``fragment_attach_m`` of a person's points is part of that person
    fragment_max_m: float = 0.6
    fragment_attach_m: float = 0.5
    alpha: float = 0.7
    beta: float = 0.3
    seed: int = 0

    def __post_init__(self):
        for name in ("ground_threshold_m", "max_height_m", "max_range_m", "background_voxel_m", "cluster_radius_m",
                     "gate_m"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ShapeError(f"{name}: must be a positive number of metres, got {v!r}")
        for name in ("min_person_separation_m", "fragment_max_m", "fragment_attach_m"):  # 0 turns it off
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ShapeError(f"{name}: must be a number of metres >= 0, got {v!r}")
        if int(self.established_hits) < 1:
            raise ShapeError(f"established_hits: {self.established_hits}; a track is matched in at least 1 sweep")
        if not (np.isfinite(self.ground_hold_ratio) and self.ground_hold_ratio >= 0):
            raise ShapeError(f"ground_hold_ratio: must be a number >= 0, got {self.ground_hold_ratio!r}")
        if not 0 < self.background_occupancy <= 1:
            raise ShapeError(f"background_occupancy: {self.background_occupancy} outside (0, 1]")
        if self.num_points < 8:
            raise ShapeError(f"num_points: {self.num_points}; the pose model needs at least 8 points")


@dataclass(frozen=True)
class PeopleFrame:
    """People found in one sweep.

    track_ids (P,) int64; centroids (P, 3) metres world; points (P, num_points, 3) float32
    normalised (see :func:`normalise_points`); yaw_rad (P,) the normalisation rotation;
    num_raw_points (P,) points in each person's cluster; labels (M,) int64 per input point: its
    person's track id or -1; ground (4,) plane ``n . p + d = 0`` with ``|n| = 1``, ``n_z > 0``;
    velocities_xy (P, 2) m/s world, each track's filtered ground velocity (zero for a new track;
    None when not known, e.g. a frame built by hand).
    """

    sensor_id: str
    t: float
    seq: int
    track_ids: np.ndarray
    centroids: np.ndarray
    points: np.ndarray
    yaw_rad: np.ndarray
    num_raw_points: np.ndarray
    labels: np.ndarray
    ground: np.ndarray
    velocities_xy: np.ndarray | None = None

    @property
    def num_persons(self) -> int:
        return len(self.track_ids)


# ----------------------------------------------------------------------------- helpers
def fit_ground_plane(xyz: np.ndarray, *, threshold_m: float = 0.08, max_tilt_deg: float = 12.0, iterations: int = 48,
                     sample: int = 3000, rng: np.random.Generator | None = None, prior: np.ndarray | None = None):
    """RANSAC ground plane of points ``xyz`` (N, 3) metres -> (4,) ``[nx, ny, nz, d]`` or None.

    Only planes below the origin (the sensor) whose normal is within ``max_tilt_deg`` of +z are
    hypotheses; ``prior`` (a previous plane) competes with them. The winner is refined by least
    squares (SVD) on its inliers. Returns None when fewer than 3 points lie below the sensor.

    >>> rng = np.random.default_rng(0)
    >>> g = np.c_[rng.uniform(-10, 10, (500, 2)), np.full(500, -1.8)]
    >>> (np.round(fit_ground_plane(g, rng=rng), 3) + 0.0).tolist()
    [0.0, 0.0, 1.0, 1.8]
    """
    xyz = np.asarray(xyz, dtype=float)
    return _fit_ground_plane_rows(xyz, np.flatnonzero(xyz[:, 2] < -0.2), threshold_m=threshold_m,
                                  max_tilt_deg=max_tilt_deg, iterations=iterations, sample=sample,
                                  rng=rng if rng is not None else np.random.default_rng(0), prior=prior)


def _fit_ground_plane_rows(xyz: np.ndarray, rows: np.ndarray, *, threshold_m: float, max_tilt_deg: float,
                           iterations: int, sample: int, rng: np.random.Generator, prior: np.ndarray | None):
    """:func:`fit_ground_plane` on the candidate points ``xyz[rows]`` (rows: indices of points below -0.2 m).

    Only the ``sample`` rows drawn are gathered, so a sweep of 100 000 points is not copied.
    """
    cand = _ground_candidates(xyz, rows, sample, rng)
    if cand is None:
        return None
    return _ransac_ground(cand, threshold_m=threshold_m, max_tilt_deg=max_tilt_deg, iterations=iterations,
                          rng=rng, prior=prior)[0]


def _ground_candidates(xyz: np.ndarray, rows: np.ndarray, sample: int, rng: np.random.Generator):
    """At most ``sample`` of the points ``xyz[rows]`` (M, 3) drawn without replacement, or None under 3."""
    if len(rows) < 3:
        return None
    if len(rows) > sample:
        rows = rows[rng.choice(len(rows), sample, replace=False)]
    return xyz[rows]


def _ransac_ground(cand: np.ndarray, *, threshold_m: float, max_tilt_deg: float, iterations: int,
                   rng: np.random.Generator, prior: np.ndarray | None):
    """RANSAC + least squares on the candidates ``cand`` (M, 3) -> (plane (4,) or None, winner's inliers)."""
    # favour the lowest points as seeds: the ground is the lowest large surface
    low = cand[cand[:, 2] <= np.quantile(cand[:, 2], 0.5)] if len(cand) > 30 else cand
    idx = rng.integers(0, len(low), (iterations, 3))
    a, b, c = low[idx[:, 0]], low[idx[:, 1]], low[idx[:, 2]]
    n = np.cross(b - a, c - a)
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-9
    n = n[ok] / norm[ok, None]
    n *= np.sign(n[:, 2:3] + 1e-12)
    d = -np.einsum("ij,ij->i", n, a[ok])
    cos_tilt = np.cos(np.deg2rad(max_tilt_deg))
    good = (n[:, 2] >= cos_tilt) & (d > 0.2)  # plane below the sensor: n . 0 + d > 0
    planes = np.c_[n[good], d[good]]
    if prior is not None:
        planes = np.vstack([planes, np.asarray(prior, float)[None]])
    if len(planes) == 0:
        return None, 0
    dist = np.abs(cand @ planes[:, :3].T + planes[:, 3])
    score = (dist < threshold_m).sum(axis=0)
    best = planes[int(np.argmax(score))]
    return _refine_ground(cand, best, threshold_m, cos_tilt)


def _refine_ground(cand: np.ndarray, plane: np.ndarray, threshold_m: float, cos_tilt: float):
    """Least-squares (SVD) refit of ``plane`` (4,) on its inliers among ``cand`` -> (plane (4,), inliers).

    The refit is kept only when its normal stays within the tilt limit (``n_z >= cos_tilt``);
    inliers counts the candidates within ``threshold_m`` of the plane given.
    """
    # compress, not a boolean index: the same rows, a third of the time on 3 000 candidates
    inl = cand.compress(np.abs(cand @ plane[:3] + plane[3]) < threshold_m, axis=0)
    if len(inl) >= 3:
        mu = inl.mean(axis=0)
        q = inl - mu
        # the normal: the least principal axis, from the 3 x 3 scatter (the SVD's last right vector)
        _, evec = np.linalg.eigh(q.T @ q)
        nn = evec[:, 0] * np.sign(evec[2, 0] + 1e-12)
        if nn[2] >= cos_tilt:
            plane = np.append(nn, -nn @ mu)
    return plane, len(inl)


def farthest_point_sample(points: np.ndarray, counts: np.ndarray, num: int) -> np.ndarray:
    """Batched farthest-point sampling: points (P, M, 3) padded, counts (P,) valid rows -> (P, num) indices.

    Starts at each set's point farthest from its mean; sets with fewer than ``num`` points
    repeat points once all have been picked (their indices cycle). Vectorised over people; people
    of similar point counts run together (:func:`_size_buckets`) so that a few large clusters do
    not make every small one pay for their padding. Each set's answer depends on that set alone.
    """
    P, M, _ = points.shape
    out = np.zeros((P, num), dtype=np.int64)
    if P == 0:
        return out
    counts = np.asarray(counts)
    for rows in _size_buckets(counts):
        m = max(int(counts[rows].max()), 1)
        fps = _fps_pairwise if len(rows) * m * m <= PAIRWISE_FPS_MAX_ELEMENTS else _fps_padded
        out[rows] = fps(points[rows, :m], counts[rows], num)
    return out


#: a group of P sets of at most M points is sampled from its squared distances of all pairs computed first
#: (:func:`_fps_pairwise`, the same picks) when P M^2 is at most this: P M^2 distances instead of ``num`` P M, but
#: then 2 numpy calls a pick for one set, 5 for several, instead of 9. Measured on the shared 2-core machine
#: (2026-12-22, 96 picks, load ~9) the two cost the same near M = 370 for one set and P M^2 = 80 000-100 000 for
#: two to four; the pairwise is 0.37-0.63 times the loop for one set of 100-250 points, 0.68-0.78 for two of
#: 100-150. At 32 beams the sampled people of a sweep are usually one or two of 100-190 points; at 64 beams four
#: or five of up to ~530 (the loop)
PAIRWISE_FPS_MAX_ELEMENTS = 65536


def _size_buckets(counts: np.ndarray, *, min_elements: int = 16384) -> list[np.ndarray]:
    """Indices of the sets grouped by ``ceil(log2(count))`` (padding within a group at most 2x).

    Each group costs a fixed ~10 numpy calls per sampled point, so the sets stay in one group
    while their padded array is small (``min_elements``) or at most twice their points.
    """
    padded = len(counts) * int(counts.max())
    if padded <= max(min_elements, 2 * int(counts.sum())):
        return [np.arange(len(counts))]
    key = np.ceil(np.log2(np.maximum(counts, 1))).astype(np.int64)
    return [np.flatnonzero(key == k) for k in np.unique(key)]


def _fps_padded(points: np.ndarray, counts: np.ndarray, num: int) -> np.ndarray:
    """:func:`farthest_point_sample` on one group of sets: points (P, M, 3), counts (P,) -> (P, num)."""
    P, M, _ = points.shape
    valid = np.arange(M)[None, :] < counts[:, None]
    mean = np.where(valid[..., None], points, 0).sum(1) / np.maximum(counts, 1)[:, None]
    d0 = np.where(valid, np.linalg.norm(points - mean[:, None], axis=-1), -np.inf)
    cur = np.argmax(d0, axis=1)
    mind = np.where(valid, np.inf, -np.inf)
    rows = np.arange(P)
    base = rows * M  # flat index of each set's first row in a (P, M) array
    xyz = np.ascontiguousarray(np.moveaxis(points, 2, 0))  # (3, P, M)
    xyz_flat = xyz.reshape(3, P * M)
    diff = np.empty_like(xyz)
    dx, dy, dz = diff
    d = np.empty((P, M))
    mind_flat = mind.reshape(P * M)  # a view: writes go to mind
    picked = np.where(counts > 0, -1.0, -np.inf)  # every pick is a valid point unless the set is empty
    # a set is exhausted once every one of its points has been picked: after every count-th pick, when its
    # cycle restarts at its first point (so small sets repeat evenly); known in advance, no test per pick
    step = np.arange(1, num + 1)[:, None]
    restart = (counts[None, :] > 0) & (step % np.maximum(counts, 1)[None, :] == 0)  # (num, P)
    restart_at = restart.any(axis=1).tolist()
    fresh = mind.copy()
    picks = np.empty((num + 1, P), dtype=np.int64)  # row k: pick k as flat indices into (P, M)
    np.add(base, cur, out=picks[0])
    centre = np.empty((3, P))
    centre_b = centre.reshape(3, P, 1)
    best = np.empty(P, dtype=np.int64)
    # ndarray methods, not the np.take / np.argmax wrappers nor fancy-index assignment: less Python a pick
    take, argmax, put = xyz_flat.take, mind.argmax, mind_flat.put
    for k in range(num):
        at = picks[k]
        # squared distances to the current picks, summed x + y + z in that order (as np.sum over xyz); two
        # adds, not np.add.reduce over the outer axis (the same bits, but its set-up cost 4-11 % of the loop)
        take(at, axis=1, out=centre)
        np.subtract(xyz, centre_b, out=diff)
        np.multiply(diff, diff, out=diff)
        np.add(dx, dy, out=d)
        np.add(d, dz, out=d)
        np.minimum(mind, d, out=mind)
        put(at, picked)
        argmax(axis=1, out=best)
        nxt = picks[k + 1]
        np.add(base, best, out=nxt)
        if restart_at[k]:
            done = restart[k]
            mind[done] = fresh[done]
            nxt[done] = base[done]
    out = picks[:num].T - base[:, None]
    return np.ascontiguousarray(out)


def _fps_pairwise(points: np.ndarray, counts: np.ndarray, num: int) -> np.ndarray:
    """:func:`_fps_padded` with the squared distances of every pair of points computed first: the same picks.

    ``D[p, j, i] = (x_i - x_j)^2 + (y_i - y_j)^2 + (z_i - z_j)^2`` summed in that order is, element by element,
    the arithmetic :func:`_fps_padded` does for the pick ``j`` (a subtraction, a product, two adds: numpy's
    elementwise operations round each element alone), so its row ``j`` is the bits the loop computes, and the
    loop keeps only the running minimum, the masking of the picks and the ``argmax`` (for a single set on its
    rows as views, the picks as Python ints). (P, M, 3), (P,) -> (P, num).
    """
    P, M, _ = points.shape
    valid = np.arange(M)[None, :] < counts[:, None]
    mean = np.where(valid[..., None], points, 0).sum(1) / np.maximum(counts, 1)[:, None]
    d0 = np.where(valid, np.linalg.norm(points - mean[:, None], axis=-1), -np.inf)
    cur = np.argmax(d0, axis=1)
    mind = np.where(valid, np.inf, -np.inf)
    base = np.arange(P) * M  # flat index of each set's first row in a (P, M) array
    xyz = np.ascontiguousarray(np.moveaxis(points, 2, 0))  # (3, P, M)
    diff = xyz[:, :, None, :] - xyz[:, :, :, None]  # (3, P, M, M): [c, p, j, i] = xyz[c, p, i] - xyz[c, p, j]
    np.multiply(diff, diff, out=diff)
    dist = np.add(diff[0], diff[1])
    np.add(dist, diff[2], out=dist)
    del diff
    picked = np.where(counts > 0, -1.0, -np.inf)
    step = np.arange(1, num + 1)[:, None]
    restart = (counts[None, :] > 0) & (step % np.maximum(counts, 1)[None, :] == 0)  # (num, P), as _fps_padded
    restart_at = restart.any(axis=1).tolist()
    fresh = mind.copy()
    if P == 1:  # one set (the usual case at 32 beams): its rows as views, the picks as Python ints
        m0, d0, fresh0, mark = mind[0], dist[0], fresh[0], float(picked[0])
        out = [int(cur[0])]
        for k in range(num - 1):
            at = out[-1]
            np.minimum(m0, d0[at], out=m0)
            m0[at] = mark
            if restart_at[k]:
                m0[:] = fresh0
                out.append(0)
            else:
                out.append(int(m0.argmax()))
        return np.array([out], dtype=np.int64)
    dist_rows = dist.reshape(P * M, M)  # row base[p] + j: set p's squared distances to its point j
    mind_flat = mind.reshape(P * M)
    picks = np.empty((num + 1, P), dtype=np.int64)
    np.add(base, cur, out=picks[0])
    row = np.empty((P, M))
    best = np.empty(P, dtype=np.int64)
    take, argmax, put = dist_rows.take, mind.argmax, mind_flat.put
    for k in range(num):
        at = picks[k]
        take(at, axis=0, out=row)
        np.minimum(mind, row, out=mind)
        put(at, picked)
        nxt = picks[k + 1]
        argmax(axis=1, out=best)
        np.add(base, best, out=nxt)
        if restart_at[k]:
            done = restart[k]
            mind[done] = fresh[done]
            nxt[done] = base[done]
    out = picks[:num].T - base[:, None]
    return np.ascontiguousarray(out)


def normalise_points(person_points: list[np.ndarray], num_points: int = 256, *, take_small_whole: bool = True):
    """Fixed-size normalised point sets for the pose model (the :mod:`lidar_pose` input contract).

    person_points: list of P arrays (n_i, 3) metres world. Returns ``(points (P, num_points, 3)
    float32, centroids (P, 3), yaw_rad (P,))``: farthest-point samples minus the centroid (mean
    of all the person's points), rotated about z by ``-yaw`` with ``yaw = atan2(cy, cx)`` (the
    sensor then lies towards -x). World coordinates are recovered by
    :func:`denormalise_points`. A person of at most ``num_points`` points has all of them picked by any
    sampling, so those are taken as they come, repeated cyclically (``i mod n_i``) to fill the rows,
    without the sampling's ``num_points`` passes: the same set of points (its first ``n_i`` rows distinct)
    as :func:`farthest_point_sample` gives, in another order -- the same answers from a model that reads
    a set (max pooling over per-point layers: the module docstring of :mod:`freecap_core.lidar_pose`).
    ``take_small_whole=False`` samples every person (the order of :func:`farthest_point_sample`, whose first
    ``k`` rows are a farthest-point sample of ``k``: what a consumer keeping a prefix needs, e.g.
    ``training/train_lidar_pose.py``'s ``--store-points``).
    """
    P = len(person_points)
    if P == 0:
        return np.zeros((0, num_points, 3), np.float32), np.zeros((0, 3)), np.zeros(0)
    counts = np.array([len(p) for p in person_points])
    if np.any(counts == 0):
        raise FrameError("normalise_points: a person has no points")
    M = int(counts.max())
    pad = np.zeros((P, M, 3))
    for i, p in enumerate(person_points):
        pad[i, : len(p)] = p
    centroids = pad.sum(1) / counts[:, None]
    idx = np.arange(num_points)[None, :] % counts[:, None]  # every point, cyclically: the sets of <= num_points
    big = np.flatnonzero(counts > num_points) if take_small_whole else np.arange(P)
    if len(big):
        idx[big] = farthest_point_sample(pad[big, :int(counts[big].max())], counts[big], num_points)
    sel = pad[np.arange(P)[:, None], idx] - centroids[:, None]
    yaw = np.arctan2(centroids[:, 1], centroids[:, 0])
    c, s = np.cos(-yaw), np.sin(-yaw)
    x = c[:, None] * sel[..., 0] - s[:, None] * sel[..., 1]
    y = s[:, None] * sel[..., 0] + c[:, None] * sel[..., 1]
    out = np.stack([x, y, sel[..., 2]], axis=-1).astype(np.float32)
    return out, centroids, yaw


def denormalise_points(local: np.ndarray, centroids: np.ndarray, yaw_rad: np.ndarray) -> np.ndarray:
    """Inverse of :func:`normalise_points`: (P, K, 3) normalised -> world metres."""
    local = np.asarray(local, dtype=float)
    c, s = np.cos(yaw_rad)[:, None], np.sin(yaw_rad)[:, None]
    x = c * local[..., 0] - s * local[..., 1]
    y = s * local[..., 0] + c * local[..., 1]
    return np.stack([x, y, local[..., 2]], axis=-1) + np.asarray(centroids, float)[:, None, :]


_DIRS = np.array([(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)], dtype=float).T
_HALF_STENCIL = [(dx, dy) for dx in range(-2, 3) for dy in range(-2, 3) if (dx, dy) > (0, 0)]
# per stencil offset, the direction (a column of _DIRS) nearest to it and the one nearest to its opposite
_TOWARDS = np.array([[int(np.argmax(np.array(o) @ _DIRS / np.linalg.norm(_DIRS, axis=0))),
                      int(np.argmax(-np.array(o) @ _DIRS / np.linalg.norm(_DIRS, axis=0)))] for o in _HALF_STENCIL])


def radius_components(xy: np.ndarray, radius_m: float) -> np.ndarray:
    """Connected components of the graph joining points ``xy`` (N, 2) metres no more than ``radius_m`` apart.

    Returns (N,) int64 labels numbered by each component's first point (the numbering of
    ``scipy.sparse.csgraph.connected_components`` on the point graph, the same partition as
    ``cKDTree(xy).query_pairs(radius_m)`` gives). Works on a grid of cells of side just under
    ``radius_m / sqrt(2)``: the points of one cell are all within ``radius_m`` of each other, so
    only cell pairs up to two cells apart need a test, and each is decided without looking at
    its points when it can be: linked when two of the cells' extreme points (in 8 directions) are
    within the radius, apart when their bounding boxes are farther than that; only the rest
    compare all their point pairs. The cost grows with the occupied cells, not with the point
    pairs (a person scanned by 64 beams has some 50 000 pairs within 0.25 m).

    >>> radius_components(np.array([[0.0, 0.0], [3.0, 0.0], [0.2, 0.0], [3.1, 0.1]]), 0.25).tolist()
    [0, 1, 0, 1]
    """
    xy = np.asarray(xy, dtype=float)
    n = len(xy)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    r2 = radius_m * radius_m
    side = radius_m / np.sqrt(2.0) * (1.0 - 1e-6)
    cxy = np.floor(xy / side).astype(np.int64)
    cxy -= cxy.min(axis=0)
    width = int(cxy[:, 1].max()) + 5
    key = (cxy[:, 0] + 2) * width + (cxy[:, 1] + 2)
    order = np.argsort(key, kind="stable")
    skey = key[order]
    starts = np.flatnonzero(np.concatenate(([True], skey[1:] != skey[:-1])))
    ukeys = skey[starts]
    nc = len(ukeys)
    ends = np.append(starts[1:], n)  # one past each cell's last sorted row
    cell_of_sorted = np.repeat(np.arange(nc), ends - starts)
    cell = np.empty(n, dtype=np.int64)
    cell[order] = cell_of_sorted
    sxy = xy[order]
    lo = np.minimum.reduceat(sxy, starts, axis=0)  # (nc, 2) bounding boxes
    hi = np.maximum.reduceat(sxy, starts, axis=0)
    # the extreme points of each cell in 8 directions (indices into sxy)
    proj = sxy @ _DIRS  # (n, 8)
    # per cell and direction the point of largest projection, the last such row on ties: one reduction
    # over the cell-sorted rows instead of a sort per direction
    top = np.maximum.reduceat(proj, starts, axis=0)  # (nc, 8)
    at_top = proj == top[cell_of_sorted]
    ext = np.maximum.reduceat(np.where(at_top, np.arange(n)[:, None], -1), starts, axis=0)
    # occupied cell pairs up to two cells apart (each pair once), all stencil offsets in one search
    offsets = np.array([dx * width + dy for dx, dy in _HALF_STENCIL], dtype=np.int64)
    nb = (ukeys[:, None] + offsets[None, :]).reshape(-1)
    j = np.minimum(np.searchsorted(ukeys, nb), nc - 1)
    hit = np.flatnonzero(ukeys[j] == nb)
    a, b, s_of = hit // len(offsets), j[hit], hit % len(offsets)
    gap = np.maximum(0.0, np.maximum(lo[b] - hi[a], lo[a] - hi[b]))
    maybe = (gap * gap).sum(1) <= r2
    a, b, s_of = a[maybe], b[maybe], s_of[maybe]
    # first the two points the cells push farthest towards each other (one distance per pair: most
    # pairs inside a person are linked by it), then all 8 x 8 extreme points on the pairs left
    linked = ((sxy[ext[a, _TOWARDS[s_of, 0]]] - sxy[ext[b, _TOWARDS[s_of, 1]]]) ** 2).sum(1) <= r2
    rest = np.flatnonzero(~linked)
    pa, pb = sxy[ext[a[rest]]], sxy[ext[b[rest]]]  # (R, 8, 2)
    linked[rest] = ((pa[:, :, None, :] - pb[:, None, :, :]) ** 2).sum(-1).reshape(len(rest), 64).min(1) <= r2
    undecided = np.flatnonzero(~linked)
    if len(undecided):  # undecided by the bounds (a few pairs a sweep): all their point pairs, in one pass
        linked[undecided] = _cells_touch(sxy, starts, ends, a[undecided], b[undecided], r2)
    root = _cell_components(nc, a[linked], b[linked])
    # number the components by their first point, as a point-level connected_components does
    # (a cell's first point is order[starts]: the argsort is stable, so per cell instead of per point)
    first = np.full(nc, n, dtype=np.int64)
    np.minimum.at(first, root, order[starts])
    roots = np.flatnonzero(root == np.arange(nc))
    rank = np.empty(nc, dtype=np.int64)
    rank[roots[np.argsort(first[roots])]] = np.arange(len(roots))
    return rank[root[cell]]


def _cells_touch(sxy: np.ndarray, starts: np.ndarray, ends: np.ndarray, ca: np.ndarray, cb: np.ndarray,
                 r2: float) -> np.ndarray:
    """Whether cell ``ca[k]`` holds a point within ``sqrt(r2)`` of one of cell ``cb[k]``'s -> (K,) bool.

    ``sxy`` (n, 2) the points sorted by cell, cell ``c`` its rows ``starts[c]:ends[c]``. Every point pair of
    every cell pair at once, its squared distance ``dx^2 + dy^2`` as the pair-by-pair test summed it.
    """
    na, nb = ends[ca] - starts[ca], ends[cb] - starts[cb]
    pairs = na * nb  # point pairs of each cell pair
    owner = np.repeat(np.arange(len(ca)), pairs)
    k = np.arange(int(pairs.sum())) - np.repeat(np.cumsum(pairs) - pairs, pairs)  # pair index within its cell pair
    ia = starts[ca][owner] + k // nb[owner]
    ib = starts[cb][owner] + k % nb[owner]
    dx = sxy[ia, 0] - sxy[ib, 0]
    dy = sxy[ia, 1] - sxy[ib, 1]
    near = dx * dx + dy * dy <= r2
    return np.bincount(owner[near], minlength=len(ca)) > 0


def _cell_components(n: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Connected components of the undirected graph on nodes ``0..n-1`` with edges ``(a[i], b[i])`` -> (n,) int64:
    each node's root, the smallest node of its component.

    Hooking and pointer jumping (Shiloach-Vishkin), vectorised: every node points to a node no larger than
    itself; each round hooks the larger root of every edge whose ends have different roots onto the smaller,
    then jumps the pointers to the roots. The same partition as ``scipy.sparse.csgraph.connected_components``
    without its sparse-matrix set-up (the cell graph of a sweep has a few hundred nodes, so that set-up
    cost more than the search). A handful of rounds on a sweep's cells (sorted by position: a person's cells
    are near each other in the numbering).
    """
    root = np.arange(n, dtype=np.int64)
    while len(a):
        ra, rb = root[a], root[b]
        apart = ra != rb
        if not apart.any():
            return root
        ra, rb = ra[apart], rb[apart]
        a, b = a[apart], b[apart]
        low = np.minimum(ra, rb)
        np.minimum.at(root, ra, low)
        np.minimum.at(root, rb, low)
        while True:  # pointer jumping: every node to its root
            up = root[root]
            if np.array_equal(up, root):
                break
            root = up
    return root


def _voxel_keys(xyz: np.ndarray, size: float) -> np.ndarray:
    v = np.floor(xyz / size).astype(np.int64) + (1 << 20)
    return (v[:, 0] << 42) | (v[:, 1] << 21) | v[:, 2]


@dataclass
class _Track:
    tid: int
    pos: np.ndarray
    vel: np.ndarray
    t: float
    hits: int = 1
    missed: int = 0
    confirmed: bool = False


# --------------------------------------------------------------------------- the stage
class LidarPeople:
    """Stateful per-sensor segmentation + tracking. ``process(sweep) -> PeopleFrame``.

    ``stats``: sweeps, empty (sweeps with no points), no_ground, ground_refits (sweeps whose ground
    RANSAC ran: the previous plane did not hold, step 1), clusters, rejected (clusters
    failing the shape filter), merges_split (clusters split among tracks), tracks_started,
    tracks_absorbed (tracks ended as part of an older track's person, step 4), fragments_attached
    (non-person clusters added to a person, step 5).
    """

    def __init__(self, config: PeopleConfig | None = None):
        self.config = config or PeopleConfig()
        self._rng = np.random.default_rng(self.config.seed)
        self._ground: np.ndarray | None = None
        self._ground_fraction = 0.0  # inlier fraction of the sampled candidates at the last RANSAC fit
        self._t0: float | None = None
        self._bg_counts: dict[int, int] = {}
        self._bg_sweeps = 0
        self._bg_keys: np.ndarray | None = None  # sorted keys once learnt
        self._tracks: list[_Track] = []
        self._next_id = 0
        self.stats = {"sweeps": 0, "empty": 0, "no_ground": 0, "ground_refits": 0, "clusters": 0, "rejected": 0,
                      "merges_split": 0,
                      "tracks_started": 0, "tracks_absorbed": 0, "fragments_attached": 0}

    @property
    def background_ready(self) -> bool:
        return self._bg_keys is not None

    @property
    def ground(self) -> np.ndarray | None:
        return None if self._ground is None else self._ground.copy()

    # ------------------------------------------------------------------ background
    def _learn_background(self, keys_static: np.ndarray, t: float, people_keys: list[np.ndarray]) -> None:
        cfg = self.config
        uniq = np.unique(keys_static)
        for k in uniq.tolist():
            self._bg_counts[k] = self._bg_counts.get(k, 0) + 1
        self._bg_sweeps += 1
        if t - self._t0 >= cfg.background_seconds:
            need = cfg.background_occupancy * self._bg_sweeps
            keys = np.array([k for k, c in self._bg_counts.items() if c >= need], dtype=np.int64)
            # dilate by one voxel in x and y
            off = np.array([(dx << 42) + (dy << 21) for dx in (-1, 0, 1) for dy in (-1, 0, 1)], dtype=np.int64)
            keys = np.unique((keys[:, None] + off[None, :]).reshape(-1)) if len(keys) else keys
            protect = []
            for pk in people_keys:  # people present now are never background
                uk = np.unique(pk)
                protect.append((uk[:, None] + off[None, :]).reshape(-1))
            if protect and len(keys):
                keys = keys[~np.isin(keys, np.concatenate(protect))]
            self._bg_keys = keys
            self._bg_counts = {}

    def _is_background(self, xyz: np.ndarray) -> np.ndarray:
        if self._bg_keys is None or len(self._bg_keys) == 0:
            return np.zeros(len(xyz), bool)
        k = _voxel_keys(xyz, self.config.background_voxel_m)
        i = np.clip(np.searchsorted(self._bg_keys, k), 0, len(self._bg_keys) - 1)
        return self._bg_keys[i] == k

    # ------------------------------------------------------------------ ground
    def _fit_ground(self, cand: np.ndarray | None) -> np.ndarray | None:
        """This sweep's ground plane (4,) from its sampled candidates ``cand`` (M, 3), or None (step 1).

        The previous plane is tested first: when the fraction of ``cand`` within
        ``ground_threshold_m`` of it is at least ``ground_hold_ratio`` times that fraction at the
        last RANSAC fit, it holds and is only refined by least squares on its inliers (the answer
        RANSAC gives when the previous plane wins, as it does on a steady floor). Otherwise
        RANSAC runs, the previous plane competing, and ``stats["ground_refits"]`` counts it.
        A counted inlier test, so the choice is the same on every machine.
        """
        cfg = self.config
        if cand is None:
            return None
        cos_tilt = np.cos(np.deg2rad(cfg.ground_max_tilt_deg))
        if self._ground is not None:
            plane, inliers = _refine_ground(cand, self._ground, cfg.ground_threshold_m, cos_tilt)
            if inliers >= 3 and inliers >= cfg.ground_hold_ratio * self._ground_fraction * len(cand):
                return plane
        plane, inliers = _ransac_ground(cand, threshold_m=cfg.ground_threshold_m,
                                        max_tilt_deg=cfg.ground_max_tilt_deg, iterations=cfg.ransac_iterations,
                                        rng=self._rng, prior=self._ground)
        if plane is not None:
            self.stats["ground_refits"] += 1
            self._ground_fraction = inliers / len(cand)
        return plane

    # ------------------------------------------------------------------ main
    def process(self, sweep: LidarSweep) -> PeopleFrame:
        """Segment and track the people in one sweep (see the module docstring)."""
        if not isinstance(sweep, LidarSweep):
            raise FrameError(f"LidarPeople.process: expected a LidarSweep, got {type(sweep).__name__}")
        cfg = self.config
        self.stats["sweeps"] += 1
        if self._t0 is None:
            self._t0 = sweep.t
        pts = sweep.points
        labels = np.full(len(pts), -1, dtype=np.int64)
        xyz = pts.astype(np.float64)[:, :3]  # converting the contiguous (M, 4) is ~10x faster than its slice
        in_range = xyz[:, 0] * xyz[:, 0] + xyz[:, 1] * xyz[:, 1] < cfg.max_range_m * cfg.max_range_m
        if len(xyz) == 0:
            self.stats["empty"] += 1
        # only the points below the sensor are ground candidates (as in fit_ground_plane)
        below = np.flatnonzero(in_range & (xyz[:, 2] < -0.2))
        plane = self._fit_ground(_ground_candidates(xyz, below, cfg.ransac_sample, self._rng))
        if plane is None:
            if len(xyz):
                self.stats["no_ground"] += 1
            plane = self._ground
        if plane is None:
            return self._output(sweep, [], [], labels, np.array([0.0, 0.0, 1.0, 0.0]))
        self._ground = plane
        h = xyz @ plane[:3] + plane[3]
        keep = (h > cfg.ground_threshold_m) & (h < cfg.max_height_m) & in_range
        fg_idx = np.flatnonzero(keep)
        learning = self._bg_keys is None
        is_bg = np.zeros(len(xyz), bool)
        if not learning:
            bg = self._is_background(xyz[fg_idx])
            is_bg[fg_idx[bg]] = True
            real = [tr for tr in self._tracks if tr.confirmed]
            if real and bg.any():
                pred = np.array([tr.pos + tr.vel * (sweep.t - tr.t) for tr in real])
                near, _ = cKDTree(pred).query(xyz[fg_idx[bg], :2], distance_upper_bound=cfg.keep_near_track_m)
                keep_bg = np.isfinite(near)
                bg[np.flatnonzero(bg)[keep_bg]] = False
            fg_idx = fg_idx[~bg]
        clusters, tiny = self._cluster(xyz[fg_idx, :2])
        clusters = self._split_merged(xyz[fg_idx, :2], clusters, sweep.t)
        self.stats["clusters"] += len(clusters)
        cluster_rows = [fg_idx[m] for m in clusters]  # point indices into the sweep
        shaped = self._human_shaped(xyz, h, cluster_rows)
        self.stats["rejected"] += int((~shaped).sum())
        people = [rows for rows, ok in zip(cluster_rows, shaped) if ok]
        people = self._attach_fragments(xyz, people, [rows for rows, ok in zip(cluster_rows, shaped) if not ok]
                                        + [fg_idx[m] for m in tiny])
        person_pts = [xyz[idx] for idx in people]
        if learning:
            self._learn_background(_voxel_keys(xyz[np.flatnonzero(keep)], cfg.background_voxel_m), sweep.t,
                                   [_voxel_keys(xyz[idx], cfg.background_voxel_m) for idx in people])
        if learning or not people:
            fresh = np.zeros(len(people), bool)
        else:  # mostly non-background points: the share of each person's points, all people at once
            sizes = np.array([len(idx) for idx in people])
            bg_count = np.add.reduceat(is_bg[np.concatenate(people)].astype(np.int64), np.r_[0, np.cumsum(sizes)[:-1]])
            fresh = bg_count / sizes < 0.5
        return self._output(sweep, people, person_pts, labels, plane, fresh)

    def _cluster(self, xy: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Clusters of ``xy`` (rows), and the tiny ones (under ``max(3, min_points // 2)`` points) apart."""
        if len(xy) == 0:
            return [], []
        lab = radius_components(xy, self.config.cluster_radius_m)
        order = np.argsort(lab, kind="stable")
        bounds = [0, *(np.flatnonzero(np.diff(lab[order])) + 1).tolist(), len(order)]
        groups = [order[a:b] for a, b in zip(bounds[:-1], bounds[1:])]  # np.split's pieces, without its per-piece calls
        least = max(3, self.config.min_points // 2)
        return [g_ for g_ in groups if len(g_) >= least], [g_ for g_ in groups if len(g_) < least]

    def _attach_fragments(self, xyz: np.ndarray, people: list[np.ndarray], others: list[np.ndarray]):
        """People's point indices with their fragments added (step 5): an arm or hand a beam gap off its body.

        A cluster that is not a person (``others``: rejected by the shape filter, or tiny) and no
        larger than ``fragment_max_m`` (the diagonal of its x/y bounding box) joins the person
        owning the nearest point to it in x/y, when that point is within ``fragment_attach_m``.
        """
        cfg = self.config
        if not people or not others:
            return people
        sizes = np.array([len(o) for o in others])
        starts = np.r_[0, np.cumsum(sizes)[:-1]]
        oxy = xyz[np.concatenate(others), :2]
        ext = np.maximum.reduceat(oxy, starts) - np.minimum.reduceat(oxy, starts)
        frags = [o for o, e in zip(others, np.hypot(ext[:, 0], ext[:, 1])) if e <= cfg.fragment_max_m]
        if not frags:
            return people
        sizes = np.array([len(f) for f in frags])
        starts = np.r_[0, np.cumsum(sizes)[:-1]]
        owner = np.repeat(np.arange(len(people)), [len(p) for p in people])
        d, k = cKDTree(xyz[np.concatenate(people), :2]).query(xyz[np.concatenate(frags), :2])
        # per fragment its point nearest to a person (the first of equals, as argmin): one pass for all fragments
        closest = np.minimum.reduceat(d, starts)
        seg = np.repeat(np.arange(len(frags)), sizes)
        at_min = np.flatnonzero(d == closest[seg])
        nearest = at_min[np.r_[0, np.flatnonzero(np.diff(seg[at_min])) + 1]]
        add: dict[int, list[np.ndarray]] = {}
        for f in np.flatnonzero(d[nearest] <= cfg.fragment_attach_m).tolist():
            add.setdefault(int(owner[k[nearest[f]]]), []).append(frags[f])
        self.stats["fragments_attached"] += sum(len(v) for v in add.values())
        return [np.concatenate([p, *add[i]]) if i in add else p for i, p in enumerate(people)]

    def _predict(self, t: float) -> np.ndarray:
        if not self._tracks:
            return np.zeros((0, 2))
        return np.array([tr.pos + tr.vel * (t - tr.t) for tr in self._tracks])

    def _split_merged(self, xy: np.ndarray, clusters: list[np.ndarray], t: float) -> list[np.ndarray]:
        """Split clusters holding the predictions of >= 2 established tracks among them (k-means seeded there).

        Only tracks matched in ``established_hits`` sweeps seed a split: a track born from a fragment
        (an arm a beam gap off its body) would otherwise cut its person in two every sweep and keep
        both ids alive. Parts whose centres end up closer than ``min_person_separation_m`` are one
        person: the younger track (fewer hits) is absorbed, i.e. ended, and the split redone without it.
        """
        cfg = self.config
        tracks = [tr for tr in self._tracks if tr.hits >= cfg.established_hits]
        if len(tracks) < 2 or not clusters:
            return clusters
        pred = np.array([tr.pos + tr.vel * (t - tr.t) for tr in tracks])
        lab = np.full(len(xy), -1)
        for ci, m in enumerate(clusters):
            lab[m] = ci
        dist, near = cKDTree(xy).query(pred)
        owner = np.where(dist < 0.4, lab[near], -1)
        out, absorbed = [], set()
        n_held = np.bincount(owner[owner >= 0], minlength=len(clusters))
        for ci, m in enumerate(clusters):
            if n_held[ci] < 2:  # most clusters: nothing to split
                out.append(m)
                continue
            held = np.flatnonzero(owner == ci).tolist()  # indices into tracks / pred
            p = xy[m]
            while len(held) >= 2:
                cent = pred[held].copy()
                for _ in range(5):  # k-means seeded at the predicted positions
                    a = np.argmin(((p[:, None] - cent[None]) ** 2).sum(-1), axis=1)
                    for k in range(len(cent)):
                        if np.any(a == k):
                            cent[k] = p[a == k].mean(0)
                gap = np.linalg.norm(cent[:, None] - cent[None], axis=-1) + np.diag(np.full(len(cent), np.inf))
                i, j = np.unravel_index(np.argmin(gap), gap.shape)
                if gap[i, j] >= cfg.min_person_separation_m:
                    break
                young = held[i] if tracks[held[i]].hits < tracks[held[j]].hits else held[j]
                absorbed.add(tracks[young].tid)
                held.remove(young)
            if len(held) < 2:
                out.append(m)
                continue
            self.stats["merges_split"] += 1
            out.extend(m[a == k] for k in range(len(held)) if np.sum(a == k) >= 3)
        if absorbed:
            self.stats["tracks_absorbed"] += len(absorbed)
            self._tracks = [tr for tr in self._tracks if tr.tid not in absorbed]
        return out

    def _human_shaped(self, xyz: np.ndarray, h: np.ndarray, clusters: list[np.ndarray]) -> np.ndarray:
        """The shape filter for all clusters at once (point indices into xyz / h) -> (C,) bool.

        Top height within ``min_height_m``..``max_height_m``, at least ``min_points`` points and the
        footprint's extent along its principal axes (arms spread included) within
        ``min_extent_m``..``max_extent_m``; per-cluster sums by ``np.add.reduceat``.
        """
        cfg = self.config
        if not clusters:
            return np.zeros(0, bool)
        sizes = np.array([len(c) for c in clusters])
        starts = np.r_[0, np.cumsum(sizes)[:-1]]
        idx = np.concatenate(clusters)
        top = np.maximum.reduceat(h[idx], starts)
        seg = np.repeat(np.arange(len(clusters)), sizes)
        xy = xyz[idx, :2]
        xy = xy - (np.add.reduceat(xy, starts) / sizes[:, None])[seg]
        cov = np.add.reduceat(xy[:, :, None] * xy[:, None, :], starts)  # (C, 2, 2)
        _, evec = np.linalg.eigh(cov)
        proj = np.einsum("ni,nij->nj", xy, evec[seg])
        extent = (np.maximum.reduceat(proj, starts) - np.minimum.reduceat(proj, starts)).max(axis=1)
        return ((sizes >= cfg.min_points) & (cfg.min_height_m <= top) & (top <= cfg.max_height_m)
                & (cfg.min_extent_m <= extent) & (extent <= cfg.max_extent_m))

    def _track(self, centroids: np.ndarray, t: float, fresh: np.ndarray) -> np.ndarray:
        cfg = self.config
        pred = self._predict(t)
        n, m = len(centroids), len(self._tracks)
        ids = np.full(n, -1, dtype=np.int64)
        matched_tracks = set()
        if n and m:
            cost = np.linalg.norm(centroids[:, None, :2] - pred[None], axis=-1)
            big = 1e6
            c = np.where(cost <= cfg.gate_m, cost, big)
            # established tracks choose first (a matching cascade): a young track, perhaps born from a
            # fragment of someone, does not take that person's detection from their own track
            est = np.array([tr.hits >= cfg.established_hits for tr in self._tracks])
            pairs = []
            for group in (np.flatnonzero(est), np.flatnonzero(~est)):
                free = np.flatnonzero(ids == -1)
                if len(group) == 0 or len(free) == 0:
                    continue
                r, col = linear_sum_assignment(c[np.ix_(free, group)])
                for i, j in zip(free[r], group[col]):
                    if c[i, j] < big:
                        ids[i] = -2  # taken
                        pairs.append((i, j))
            for i, j in pairs:
                tr = self._tracks[j]
                dt = max(t - tr.t, 1e-3)
                innov = centroids[i, :2] - pred[j]
                tr.pos = pred[j] + cfg.alpha * innov
                tr.vel = tr.vel + cfg.beta * innov / dt
                tr.t, tr.hits, tr.missed = t, tr.hits + 1, 0
                tr.confirmed = tr.confirmed or bool(fresh[i])
                ids[i] = tr.tid
                matched_tracks.add(j)
        for j, tr in enumerate(self._tracks):
            if j not in matched_tracks:
                tr.missed += 1
        self._tracks = [tr for tr in self._tracks if tr.missed <= cfg.max_missed]
        for i in np.flatnonzero(ids < 0):
            self._tracks.append(_Track(self._next_id, centroids[i, :2].copy(), np.zeros(2), t,
                                       confirmed=bool(fresh[i])))
            ids[i] = self._next_id
            self._next_id += 1
            self.stats["tracks_started"] += 1
        return ids

    def _output(self, sweep, people, person_pts, labels, plane, fresh=None) -> PeopleFrame:
        pts_n, centroids, yaw = normalise_points(person_pts, self.config.num_points)
        fresh = np.zeros(len(people), bool) if fresh is None else fresh
        ids = self._track(centroids, sweep.t, fresh)
        for tid, idx in zip(ids, people):
            labels[idx] = tid
        labels.setflags(write=False)
        vel = {tr.tid: tr.vel for tr in self._tracks}
        vxy = np.array([vel[int(i)] for i in ids], dtype=float).reshape(len(ids), 2)
        return PeopleFrame(sweep.sensor_id, sweep.t, sweep.seq, ids, centroids, pts_n, yaw,
                           np.array([len(p) for p in people], dtype=np.int64), labels, np.asarray(plane, float),
                           vxy)


__all__ = ["PeopleConfig", "PeopleFrame", "LidarPeople", "fit_ground_plane", "farthest_point_sample",
           "normalise_points", "denormalise_points", "radius_components"]
