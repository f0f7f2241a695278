"""Detector stand-ins: what an RTMPose-class 2D detector and a LiveHPS-class LiDAR 3D pose model give.

Both are computed from the exact poses of :class:`~freecap_core.synthetic.people.Crowd` with
calibrated noise (figures measured in ``docs/synthetic.md``):

- :func:`camera_detections`: COCO-17 keypoints per camera frame, per-axis pixel noise
  ``kp_noise_frac`` x the person's pixel height (x0.7 face ... x1.6 wrists, x1.5 ankles), joints
  occluded by other people (capsule z-buffer) dropped or kept with a low score and 3x noise, face
  points hidden when the head faces away, joints out of the image dropped, missed people
  (``miss_rate``, more when small or occluded), false positives (``fp_rate`` per frame), order
  shuffled every frame.
- :func:`lidar_person_estimates`: SMPL-24 joints per person with temporally correlated noise
  growing with range and beam sparsity; joints occluded from the LiDAR or outside its vertical
  field of view get 2.2x noise and a low confidence; people beyond range or mostly occluded are
  not emitted.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ..camera import distort_normalized
from ..skeleton import NUM_COCO, NUM_JOINTS, SMPL_JOINT_INDEX, smpl_to_coco, template_joints
from .config import CameraSpec, SceneConfig
from .people import Crowd, PoseBatch, capsule_endpoints

J = SMPL_JOINT_INDEX
#: Per-COCO-keypoint noise multiplier (face, shoulders, elbows, wrists, hips, knees, ankles).
COCO_NOISE_MULT = np.array([0.7, 0.7, 0.7, 0.8, 0.8, 1.0, 1.0, 1.25, 1.25, 1.6, 1.6, 1.2, 1.2, 1.2, 1.2, 1.5, 1.5])
#: Per-SMPL-joint noise multiplier of the LiDAR stand-in (torso 0.8, limbs 1.0-1.1, extremities 1.4-1.5).
SMPL_NOISE_MULT = np.array([
    0.8, 0.9, 0.9, 0.8, 1.0, 1.0, 0.8, 1.3, 1.3, 0.8, 1.4, 1.4,
    0.85, 0.85, 0.85, 0.9, 0.95, 0.95, 1.1, 1.1, 1.4, 1.4, 1.5, 1.5,
])


def _seg_closest(p, a, b):
    """Closest-point parameter s in [0, 1] on segments a->b to points p (broadcast, (..., D))."""
    ab = b - a
    denom = np.maximum(np.sum(ab * ab, axis=-1), 1e-12)
    return np.clip(np.sum((p - a) * ab, axis=-1) / denom, 0.0, 1.0)


def occlusion_2d(uv, depth, seg_uv_a, seg_uv_b, seg_z_a, seg_z_b, seg_r_px):
    """Keypoints hidden behind other people's projected capsules.

    uv (F, P, K, 2) px, depth (F, P, K) m; seg_uv_a/b (F, P, S, 2) px, seg_z_a/b (F, P, S) m,
    seg_r_px (F, P, S) px (negative for segments behind the camera) -> (F, P, K) bool.
    A keypoint is occluded when it lies inside a capsule of another person that is at least
    0.15 m nearer to the camera at that point. Person pairs whose image boxes do not overlap,
    or whose occluder is entirely farther, are culled first.
    """
    F, P, K = depth.shape
    out = np.zeros((F, P, K), bool)
    if P < 2:
        return out
    valid = seg_r_px > 0
    r = np.where(valid, seg_r_px, 0.0)
    with np.errstate(invalid="ignore"):
        lo = np.where(valid[..., None], np.minimum(seg_uv_a, seg_uv_b) - r[..., None], np.inf).min(axis=2)  # (F, P, 2)
        hi = np.where(valid[..., None], np.maximum(seg_uv_a, seg_uv_b) + r[..., None], -np.inf).max(axis=2)
        zmin = np.where(valid, np.minimum(seg_z_a, seg_z_b), np.inf).min(axis=2)  # (F, P)
        zmax_kp = np.where(np.isfinite(depth), depth, -np.inf).max(axis=2)
    # occludee i, occluder j
    overlap = np.all((lo[:, None, :, :] <= hi[:, :, None, :]) & (lo[:, :, None, :] <= hi[:, None, :, :]), axis=-1)
    cand = overlap & (zmin[:, None, :] < zmax_kp[:, :, None] - 0.15) & ~np.eye(P, dtype=bool)[None]
    f, i, j = np.nonzero(cand)
    if len(f) == 0:
        return out
    f32 = np.float32
    Q = uv[f, i].astype(f32)  # (M, K, 2)
    qx, qy = Q[..., 0, None], Q[..., 1, None]  # (M, K, 1)
    A = seg_uv_a[f, j].astype(f32)  # (M, S, 2)
    V = seg_uv_b[f, j].astype(f32) - A
    ax, ay = A[:, None, :, 0], A[:, None, :, 1]  # (M, 1, S)
    vx, vy = V[:, None, :, 0], V[:, None, :, 1]
    s = np.clip(((qx - ax) * vx + (qy - ay) * vy) / np.maximum(vx * vx + vy * vy, f32(1e-12)), f32(0.0), f32(1.0))
    d2 = (qx - ax - s * vx) ** 2 + (qy - ay - s * vy) ** 2
    za = seg_z_a[f, j].astype(f32)[:, None]
    zb = seg_z_b[f, j].astype(f32)[:, None]
    z = za + s * (zb - za)
    rr = r[f, j].astype(f32)[:, None]
    with np.errstate(invalid="ignore"):
        hit = ((d2 < rr * rr) & (z < depth[f, i].astype(f32)[:, :, None] - f32(0.15))).any(axis=-1)  # (M, K)
    acc = np.zeros((F, P, K), np.int64)
    np.add.at(acc, (f, i), hit.astype(np.int64))
    return acc > 0


def occlusion_3d(joints, seg_a, seg_b, radii):
    """Joints hidden from the LiDAR (at the origin) behind other people's capsules.

    joints (F, P, Jn, 3) m; seg_a/b (F, P, S, 3) m; radii (P, S) m -> (F, P, Jn) bool. The ray
    origin->joint is tested against every capsule of every other person whose angular extent
    overlaps and who is nearer: occluded when the ray passes within the capsule's radius of its
    axis at a point nearer than the joint by 0.1 m.
    """
    F, P, Jn, _ = joints.shape
    out = np.zeros((F, P, Jn), bool)
    if P < 2:
        return out
    ends = np.concatenate([seg_a, seg_b], axis=2)  # (F, P, 2S, 3)
    cxy = ends[..., :2].mean(axis=2)  # (F, P, 2)
    rb = np.linalg.norm(ends[..., :2] - cxy[:, :, None], axis=-1).max(axis=2) + radii.max(axis=1)[None]
    dist = np.linalg.norm(cxy, axis=-1)
    half = np.arcsin(np.clip(rb / np.maximum(dist, 1e-6), 0.0, 1.0))
    half = np.where(dist <= rb, np.pi, half)
    az = np.arctan2(cxy[..., 1], cxy[..., 0])
    daz = np.abs(np.angle(np.exp(1j * (az[:, :, None] - az[:, None, :]))))  # (F, i, j)
    cand = (daz <= half[:, :, None] + half[:, None, :]) & (dist[:, None, :] - rb[:, None, :] < dist[:, :, None] + 0.3)
    cand &= ~np.eye(P, dtype=bool)[None]
    f, i, j = np.nonzero(cand)
    if len(f) == 0:
        return out
    f32 = np.float32
    q = joints[f, i].astype(f32)  # (M, Jn, 3)
    L = np.sqrt((q * q).sum(-1))[..., None]  # (M, Jn, 1)
    u = q / np.maximum(L, f32(1e-9))[..., 0, None]
    ux, uy, uz = u[..., 0, None], u[..., 1, None], u[..., 2, None]  # (M, Jn, 1)
    A = seg_a[f, j].astype(f32)  # (M, S, 3)
    V = seg_b[f, j].astype(f32) - A
    ax, ay, az_ = A[:, None, :, 0], A[:, None, :, 1], A[:, None, :, 2]  # (M, 1, S)
    vx, vy, vz = V[:, None, :, 0], V[:, None, :, 1], V[:, None, :, 2]
    B = ux * vx + uy * vy + uz * vz
    C = np.maximum(vx * vx + vy * vy + vz * vz, f32(1e-12))
    D = -(ux * ax + uy * ay + uz * az_)
    E = -(vx * ax + vy * ay + vz * az_)
    s = np.clip((E - B * D) / np.maximum(C - B * B, f32(1e-9)), f32(0.0), f32(1.0))
    px, py, pz = ax + s * vx, ay + s * vy, az_ + s * vz
    t = np.maximum(px * ux + py * uy + pz * uz, f32(0.0))
    d2 = (px - t * ux) ** 2 + (py - t * uy) ** 2 + (pz - t * uz) ** 2
    r = radii[j].astype(f32)[:, None, :]
    hit = ((d2 < r * r) & (t < L - f32(0.1))).any(axis=-1)
    acc = np.zeros((F, P, Jn), np.int64)
    np.add.at(acc, (f, i), hit.astype(np.int64))
    return acc > 0


# ---------------------------------------------------------------------------- cameras
@dataclass(frozen=True)
class CameraTrack:
    """All emitted frames of one camera, plus their truth.

    t_cam (Fc,) camera clock s; t_lidar (Fc,); R (Fc, 3, 3), t (Fc, 3) world -> camera; per frame
    lists of keypoints (D, 17, 2) px, scores (D, 17), boxes (D, 4) px and persons (D,) int64 (true
    person id of each detection, -1 for false positives).
    """

    spec: CameraSpec
    t_cam: np.ndarray
    t_lidar: np.ndarray
    R: np.ndarray
    t: np.ndarray
    keypoints: tuple
    scores: tuple
    boxes: tuple
    persons: tuple


def camera_frame_times(spec: CameraSpec, seconds: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Frame times of one camera: ``(t_cam (Fc,), t_lidar (Fc,))``; frames within [start_s, stop_s) on the LiDAR clock."""
    stop = seconds if spec.stop_s is None else min(seconds, spec.stop_s)
    first = spec.start_s + rng.uniform(0.0, 1.0 / spec.fps)
    n = max(0, int(np.floor((stop - first) * spec.fps - 1e-9)) + 1) if stop > first else 0
    t_lidar = first + np.arange(n) / spec.fps
    return t_lidar - spec.clock_offset_s, t_lidar


def _canonical_coco(crowd: Crowd) -> np.ndarray:
    """A plausible upright COCO-17 skeleton in image units (17, 2): x right, y down, height 1."""
    pb = crowd.evaluate(np.array([0.0]))
    ok = np.isfinite(pb.joints[0]).all(axis=(1, 2))
    if ok.any():
        i = int(np.flatnonzero(ok)[0])
        coco = smpl_to_coco(pb.joints[0, i], pb.head_rot[0, i], crowd.heights_m[i])
    else:  # nobody in the scene at t = 0: the upright template (y up -> z up)
        tj = template_joints(1.7)
        coco = smpl_to_coco(np.stack([tj[:, 0], tj[:, 2], tj[:, 1]], -1))
    c = coco - coco.mean(axis=0)
    xy = np.stack([c[:, 0] + c[:, 1], -c[:, 2]], axis=-1)  # rough frontal view
    h = xy[:, 1].max() - xy[:, 1].min()
    return (xy - xy.min(axis=0)) / max(h, 1e-6)


def camera_detections(spec: CameraSpec, config: SceneConfig, crowd: Crowd, seconds: float,
                      rng: np.random.Generator, poses_fn) -> CameraTrack:
    """Simulate one camera's 2D detector output over the scene (see the module docstring).

    ``poses_fn(t_lidar (Fc,)) -> (R (Fc, 3, 3), t (Fc, 3))`` gives the camera's true pose.
    Everything is vectorised over a chunk of frames x people x keypoints; only the final
    assembly (false positives, shuffling) runs per frame.
    """
    t_cam, t_lidar = camera_frame_times(spec, seconds, rng)
    R, tv = poses_fn(t_lidar)
    Fc, P = len(t_lidar), crowd.num_people
    K = spec.intrinsics.K
    dist = spec.intrinsics.dist_array if spec.intrinsics.dist is not None else None
    W, H = spec.intrinsics.width, spec.intrinsics.height
    canon = _canonical_coco(crowd)
    kps, scs, bxs, pers = [], [], [], []
    chunk = 128
    for f0 in range(0, Fc, chunk):
        sl = slice(f0, min(Fc, f0 + chunk))
        pb: PoseBatch = crowd.evaluate(t_lidar[sl], need_theta=False)
        n = len(pb.t)
        Rs, ts = R[sl], tv[sl]
        coco = smpl_to_coco(pb.joints, pb.head_rot, crowd.heights_m[None, :])  # (n, P, 17, 3)

        def proj(X, Rs=Rs, ts=ts):
            sh = X.shape
            pc = (X.reshape(len(Rs), -1, 3) @ Rs.transpose(0, 2, 1) + ts[:, None, :]).reshape(sh)
            z = pc[..., 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                xy = pc[..., :2] / np.where(z > 1e-3, z, np.nan)[..., None]
                if dist is not None:  # OpenCV (k1, k2, p1, p2, k3) lens distortion
                    xy = distort_normalized(xy, dist)
                u = K[0, 0] * xy[..., 0] + K[0, 2]
                v = K[1, 1] * xy[..., 1] + K[1, 2]
            return np.stack([u, v], -1), z

        uv, z = proj(coco)
        sa, sb = capsule_endpoints(pb.joints)
        uva, za = proj(sa)
        uvb, zb = proj(sb)
        zm = 0.5 * (za + zb)
        r_px = np.where((za > 0.2) & (zb > 0.2), crowd.capsule_radii[None] * K[0, 0] / np.maximum(zm, 0.2), -1.0)
        occ = occlusion_2d(uv, z, np.nan_to_num(uva), np.nan_to_num(uvb), za, zb, r_px)
        with np.errstate(invalid="ignore"):
            inview = (z > 0.2) & (uv[..., 0] >= 0) & (uv[..., 0] <= W - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= H - 1)
        # face points hidden when the head faces away from the camera
        centers = -np.einsum("fji,fj->fi", Rs, ts)
        view = pb.joints[:, :, J["head"]] - centers[:, None, :]
        view /= np.linalg.norm(view, axis=-1, keepdims=True)
        facing_away = np.einsum("fpi,fpi->fp", pb.head_rot[..., :, 2], view) > 0.25
        occ[..., 0:3] |= facing_away[..., None]
        # person pixel height: head top (~0.1 H above the head joint) to the lowest keypoint
        top = pb.joints[:, :, J["head"]] + np.array([0, 0, 0.1]) * crowd.heights_m[None, :, None]
        uvt, zt = proj(top[:, :, None, :])
        with np.errstate(invalid="ignore"):
            h_px = np.abs(np.where(np.isnan(uv[..., 1]), -np.inf, uv[..., 1]).max(axis=-1) - uvt[..., 0, 1])
        h_px = np.where(np.isfinite(h_px) & (zt[..., 0] > 0.2), h_px, 0.0)  # (n, P)
        ok = inview & ~occ
        good = ok.sum(axis=-1)
        occ_frac = (inview & occ).sum(-1) / np.maximum(inview.sum(-1), 1)
        miss = spec.miss_rate + 0.5 * occ_frac**2 + np.where(h_px < 60, 0.2, 0.0)
        det = (good >= 5) & (h_px >= 24) & (rng.uniform(size=(n, P)) >= miss)
        sig = spec.kp_noise_frac * h_px[..., None] * COCO_NOISE_MULT  # (n, P, 17)
        kp_occ = occ & inview
        keep_occ = kp_occ & (rng.uniform(size=kp_occ.shape) < 0.4)
        sig = np.where(kp_occ, 3.0 * sig, sig)
        shift = rng.normal(0.0, 0.3 * spec.kp_noise_frac, (n, P, 1, 2)) * h_px[..., None, None]
        kp = uv + shift + rng.normal(0.0, 1.0, uv.shape) * sig[..., None]
        sc = np.clip(0.93 - 0.2 * (COCO_NOISE_MULT - 1.0) + rng.normal(0.0, 0.05, sig.shape), 0.35, 1.0)
        sc = np.where(keep_occ, rng.uniform(0.05, 0.35, sig.shape), sc)
        valid = (ok | keep_occ) & inview
        # noise may push a keypoint just outside the image: keep it inside, like a detector would
        kp[..., 0] = np.clip(kp[..., 0], 0, W - 1)
        kp[..., 1] = np.clip(kp[..., 1], 0, H - 1)
        kp = np.where(valid[..., None], kp, np.nan)
        sc = np.where(valid, sc, 0.0)
        with np.errstate(invalid="ignore"), np.errstate(all="ignore"):
            lo = np.nanmin(np.where(valid[..., None], kp, np.inf), axis=2)
            hi = np.nanmax(np.where(valid[..., None], kp, -np.inf), axis=2)
        pad = 0.08 * (hi - lo) + 4.0
        box = np.concatenate([np.maximum(lo - pad, 0), np.minimum(hi + pad, [W - 1, H - 1])], -1)  # (n, P, 4)
        nfp = rng.poisson(spec.fp_rate, n)
        for k in range(n):
            idx = np.flatnonzero(det[k])
            fk, fs, fb, pid = kp[k, idx], sc[k, idx], box[k, idx], crowd.person_ids[idx]
            if nfp[k]:  # false positives: random plausible skeletons, low scores
                m = int(nfp[k])
                hh = rng.uniform(40.0, 0.5 * H, m)
                org = rng.uniform([0, 0], [W, H], (m, 2))
                fkp = org[:, None, :] + (canon[None] + rng.normal(0, 0.06, (m, NUM_COCO, 2))) * hh[:, None, None]
                fval = (rng.uniform(size=(m, NUM_COCO)) > 0.3) & (fkp[..., 0] >= 0) & (fkp[..., 0] <= W - 1) \
                    & (fkp[..., 1] >= 0) & (fkp[..., 1] <= H - 1)
                keep = fval.sum(-1) >= 5
                if keep.any():
                    fkp, fval = fkp[keep], fval[keep]
                    flo = np.where(fval[..., None], fkp, np.inf).min(axis=1)
                    fhi = np.where(fval[..., None], fkp, -np.inf).max(axis=1)
                    fpad = 0.08 * (fhi - flo) + 4.0
                    fk = np.concatenate([fk, np.where(fval[..., None], fkp, np.nan)])
                    fs = np.concatenate([fs, np.where(fval, rng.uniform(0.15, 0.6, fval.shape), 0.0)])
                    fb = np.concatenate([fb, np.concatenate([np.maximum(flo - fpad, 0),
                                                             np.minimum(fhi + fpad, [W - 1, H - 1])], -1)])
                    pid = np.concatenate([pid, np.full(int(keep.sum()), -1, np.int64)])
            order = rng.permutation(len(pid))
            kps.append(fk[order])
            scs.append(fs[order])
            bxs.append(fb[order])
            pers.append(pid[order].astype(np.int64))
    return CameraTrack(spec, t_cam, t_lidar, R, tv, tuple(kps), tuple(scs), tuple(bxs), tuple(pers))


# ---------------------------------------------------------------------------- LiDAR persons
@dataclass(frozen=True)
class LidarEstimates:
    """The LiDAR person stand-in over all sweeps: arrays (F, P, ...) with ``emitted`` (F, P) bool.

    joints (F, P, 24, 3) m world; confidence (F, P, 24); centroids (F, P, 3) m; body_pose
    (F, P, 24, 3) axis-angle; observed (F, P, 24) bool (joint in the LiDAR's view, not occluded);
    range_m (F, P) LiDAR-to-pelvis distance.
    """

    joints: np.ndarray
    confidence: np.ndarray
    centroids: np.ndarray
    body_pose: np.ndarray
    observed: np.ndarray
    emitted: np.ndarray
    range_m: np.ndarray


def lidar_noise_sigma(range_m, beams: int, sigma_10m: float):
    """Per-axis joint noise scale (m) of the LiDAR stand-in at ``range_m``: ``sigma_10m`` at 10 m for 32
    beams, ``x (0.55 + 0.45 (r / 10)^1.5) x (32 / beams)^0.2``."""
    r = np.asarray(range_m, float)
    return sigma_10m * (0.55 + 0.45 * (r / 10.0) ** 1.5) * (32.0 / beams) ** 0.2


def lidar_person_estimates(config: SceneConfig, crowd: Crowd, pb: PoseBatch, rng: np.random.Generator) -> LidarEstimates:
    """LiveHPS-like 3D keypoints for every person and sweep (see the module docstring)."""
    F, P = pb.joints.shape[:2]
    joints = pb.joints
    sa, sb = capsule_endpoints(joints)
    occ = np.concatenate([occlusion_3d(joints[i:i + 128], sa[i:i + 128], sb[i:i + 128], crowd.capsule_radii)
                          for i in range(0, max(F, 1), 128)]) if F else np.zeros((0, P, NUM_JOINTS), bool)
    lo, hi = np.deg2rad(config.vfov_deg)
    elev = np.arctan2(joints[..., 2], np.linalg.norm(joints[..., :2], axis=-1))
    in_fov = (elev >= lo - 0.01) & (elev <= hi + 0.01)
    rng_m = np.linalg.norm(pb.trans, axis=-1)
    with np.errstate(invalid="ignore"):  # absent people have NaN joints: never observed, never emitted
        observed = ~occ & in_fov & (rng_m[..., None] <= config.lidar_max_range_m)
    vis = observed.mean(axis=-1)
    with np.errstate(invalid="ignore"):
        emitted = (rng_m <= config.persons_max_range_m) & (vis >= 0.25) & np.isfinite(rng_m)
    # temporally correlated noise: AR(1) along sweeps, correlation 0.6 per 0.1 s
    rho = 0.6 ** (10.0 / config.lidar_hz)
    w = rng.normal(0.0, 1.0, (F, P, NUM_JOINTS + 1, 3))
    e = np.empty_like(w)
    e[0] = w[0]
    k = np.sqrt(1 - rho * rho)
    for f in range(1, F):
        e[f] = rho * e[f - 1] + k * w[f]
    sig = lidar_noise_sigma(rng_m, config.lidar_beams, config.lidar_joint_sigma_m)[..., None]  # (F, P, 1)
    mult = SMPL_NOISE_MULT[None, None, :] * np.where(observed, 1.0, 2.2) * (1.0 + 0.8 * (1.0 - vis[..., None]))
    noise = e[:, :, :NUM_JOINTS] * (sig * mult)[..., None] + e[:, :, NUM_JOINTS:] * 0.5 * sig[..., None]
    est = joints + noise
    conf_obs = np.clip(0.95 - 0.012 * (rng_m[..., None] - 3.0) + rng.normal(0, 0.03, (F, P, NUM_JOINTS)), 0.3, 1.0)
    conf = np.where(observed, conf_obs, rng.uniform(0.03, 0.3, (F, P, NUM_JOINTS)))
    # centroid of the person's points: the visible body surface, about 8 cm nearer than the skeleton
    body = np.ones(NUM_JOINTS, bool)
    body[[J["left_hand"], J["right_hand"], J["left_foot"], J["right_foot"]]] = False
    wgt = (observed & body).astype(float) + 1e-6
    cen = (joints * wgt[..., None]).sum(-2) / wgt.sum(-1)[..., None]
    toward = -cen / np.maximum(np.linalg.norm(cen, axis=-1, keepdims=True), 1e-9)
    cen = cen + 0.08 * toward + rng.normal(0, 0.02, (F, P, 3))
    # body pose: the true local rotations perturbed by ~7 deg per axis (~11 deg mean angle), global 4 deg
    nsd = np.full(NUM_JOINTS, np.deg2rad(7.0))
    nsd[0] = np.deg2rad(4.0)
    rv = rng.normal(0.0, 1.0, (F, P, NUM_JOINTS, 3)) * nsd[None, None, :, None]
    th = np.nan_to_num(pb.theta)  # absent people (NaN) are never emitted
    bp = (Rotation.from_rotvec(rv.reshape(-1, 3)) * Rotation.from_rotvec(th.reshape(-1, 3))).as_rotvec()
    return LidarEstimates(est, conf, cen, bp.reshape(F, P, NUM_JOINTS, 3), observed, emitted, rng_m)
