"""The wide scene distribution of the matching benchmark's train / validation protocol, and detector faults.

:func:`wide_scene_config` draws one scene from a distribution wider than the benchmark's hand-made scenes:
camera heights 0.5-3 m, focal lengths 20-70 mm (35 mm equivalent), portrait and landscape images, 1-20
people, people entering and leaving, static / orbiting / hand-held / following cameras, with or without K,
clock offsets up to +-0.2 s. ``split`` "train" and "validation" draw from disjoint seed streams, and the
validation scenes' people move by the procedural generator (``freestyle`` / ``wander`` in
:mod:`~freecap_core.synthetic.motions`: random smooth joint-angle signals) while training scenes use the
scripted motions: a matcher tuned on training scenes has never seen a validation motion.

:class:`DetectorFaults` and :func:`apply_faults` add the failure modes seen in real keypoints to a camera
frame: left-right swaps, one person split into two detections, wrists 150 px off for a frame, heavy-tailed
keypoint noise, missed frames (the frame never arrives); false positives come from ``CameraSpec.fp_rate``.
Nothing here changes the presets: their scenes are bit-identical with or without this module.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from ..frames import CameraKeypoints
from .config import CameraSpec, PersonSpec, SceneConfig, make_intrinsics

SPLITS = ("train", "validation")
FULL_FRAME_DIAG_MM = 43.27  # 35 mm film diagonal: f_mm / 43.27 = f / image diagonal
TRAIN_MOTIONS = (("walk", 0.4), ("idle", 0.15), ("wave", 0.1), ("run", 0.1), ("dance", 0.1), ("squat", 0.05),
                 ("jump", 0.05), ("sit", 0.05))
VALIDATION_MOTIONS = (("wander", 0.6), ("freestyle", 0.4))
PEOPLE_CHOICES = (1, 2, 3, 4, 6, 8, 12, 20)
# COCO-17 left / right keypoint pairs (eyes, ears, shoulders, elbows, wrists, hips, knees, ankles)
LR_PAIRS = ((1, 2), (3, 4), (5, 6), (7, 8), (9, 10), (11, 12), (13, 14), (15, 16))
WRISTS = (9, 10)
UPPER = np.arange(11)  # nose .. wrists; the rest (hips .. ankles) is the lower half of a split person


@dataclass(frozen=True)
class DetectorFaults:
    """Rates of the detector failure modes: ``lr_swap`` per detection, ``split`` / ``wrist_jump`` /
    ``drop_frame`` per frame, ``heavy_tail`` per keypoint (an offset of 3-20 % of the person's box diagonal);
    ``wrist_jump_px`` the wrists' offset (px)."""

    lr_swap: float = 0.01
    split: float = 0.01
    wrist_jump: float = 0.02
    wrist_jump_px: float = 150.0
    heavy_tail: float = 0.02
    drop_frame: float = 0.03


def wide_scene_config(seed: int, split: str) -> SceneConfig:
    """One scene of the wide distribution for ``split`` ("train" | "validation"), drawn from ``seed``."""
    if split not in SPLITS:
        raise ValueError(f"split {split!r}: one of {SPLITS}")
    rng = np.random.default_rng([18, SPLITS.index(split), int(seed)])
    n = int(rng.choice(PEOPLE_CHOICES))
    mix = VALIDATION_MOTIONS if split == "validation" else TRAIN_MOTIONS
    names = [m for m, _ in mix]
    w = np.array([v for _, v in mix])
    people = []
    for _ in range(n):
        motion = str(rng.choice(names, p=w / w.sum()))
        enter = leave = None
        u = rng.uniform()
        if u < 0.15:
            enter = float(rng.uniform(0.5, 3.0))
        elif u < 0.3:
            leave = float(rng.uniform(3.0, 6.0))
        people.append(PersonSpec(motion, enter_s=enter, leave_s=leave))
    side = float(rng.uniform(5.0, 9.0))
    cams = []
    for k in range(2):
        portrait = rng.uniform() < 0.3
        w_px, h_px = ((1080, 1920) if rng.uniform() < 0.5 else (720, 1280)) if portrait else \
            ((1920, 1080) if rng.uniform() < 0.5 else (1280, 720))
        f_mm = float(rng.uniform(20.0, 70.0))
        traj = str(rng.choice(["static", "static", "orbit", "handheld", "follow"]))
        # wide lenses stand closer, long ones farther (the people stay in view)
        dist = float(np.clip(rng.uniform(0.8, 1.3) * (4.0 + 0.12 * f_mm), 5.0, 14.0))
        cams.append(CameraSpec(
            camera_id=f"{traj}{k}", intrinsics=make_intrinsics(w_px, h_px, f_mm / FULL_FRAME_DIAG_MM),
            reports_K=bool(rng.uniform() < 0.6), trajectory=traj, clock_offset_s=float(rng.uniform(-0.2, 0.2)),
            azimuth_deg=float(rng.uniform(-80.0, 80.0)), distance_m=dist, height_m=float(rng.uniform(0.5, 3.0)),
            follow_person=int(rng.integers(n)), kp_noise_frac=float(rng.uniform(0.01, 0.03)),
            miss_rate=float(rng.uniform(0.02, 0.08)), fp_rate=float(rng.uniform(0.05, 0.4))))
    return SceneConfig(name=f"wide_{split}_{seed}", people=people, motion_mix=mix, cameras=cams,
                       area_center_m=(9.0, 0.0), area_size_m=(side, side))


def apply_faults(frame: CameraKeypoints, persons: np.ndarray, faults: DetectorFaults,
                 seed: int) -> tuple[CameraKeypoints | None, np.ndarray]:
    """``frame`` with detector faults drawn for (``seed``, camera, seq), and the true person of each of its
    detections (``persons`` (D,), -1 false positive; the lower half of a split person counts as a false
    positive) -> (frame, persons), or (None, persons) for a frame that never arrives."""
    rng = np.random.default_rng([int(seed), int(frame.seq), zlib.crc32(frame.camera_id.encode())])
    if rng.uniform() < faults.drop_frame:
        return None, persons
    kp = np.array(frame.keypoints, float)
    sc = np.array(frame.scores, float)
    pid = np.array(persons, np.int64)
    D = len(kp)
    if D == 0:
        return frame, pid
    lo, hi = np.nanmin(kp, axis=1), np.nanmax(kp, axis=1)
    diag = np.maximum(np.linalg.norm(hi - lo, axis=-1), 10.0)  # (D,)
    for d in np.flatnonzero(rng.uniform(size=D) < faults.lr_swap):
        for a, b in LR_PAIRS:
            kp[d, [a, b]] = kp[d, [b, a]]
            sc[d, [a, b]] = sc[d, [b, a]]
    if rng.uniform() < faults.wrist_jump:
        d = int(rng.integers(D))
        ang = rng.uniform(0.0, 2.0 * np.pi)
        kp[d, list(WRISTS)] += faults.wrist_jump_px * np.array([np.cos(ang), np.sin(ang)])
    tail = rng.uniform(size=sc.shape) < faults.heavy_tail
    if tail.any():
        mag = rng.uniform(0.03, 0.2, size=sc.shape) * diag[:, None]
        ang = rng.uniform(0.0, 2.0 * np.pi, size=sc.shape)
        kp += np.where(tail[..., None], mag[..., None] * np.stack([np.cos(ang), np.sin(ang)], -1), 0.0)
    if rng.uniform() < faults.split:
        d = int(rng.integers(D))
        lower_kp, lower_sc = kp[d].copy(), sc[d].copy()
        lower_sc[UPPER] = 0.0
        sc[d, 11:] = 0.0
        kp = np.concatenate([kp, lower_kp[None]])
        sc = np.concatenate([sc, lower_sc[None]])
        pid = np.concatenate([pid, [-1]])
    w, h = frame.image_size
    kp[..., 0] = np.clip(kp[..., 0], -0.5 * w, 1.5 * w)
    kp[..., 1] = np.clip(kp[..., 1], -0.5 * h, 1.5 * h)
    out = CameraKeypoints(frame.camera_id, frame.t, frame.seq, frame.image_size, kp, sc, K=frame.K)
    return out, pid
