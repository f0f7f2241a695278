"""Exports of captured motion: per-person tracks, AMASS-style SMPL ``.npz``, JSON and BVH.

Pure functions over arrays (no file I/O here: ``services/commands/export.py`` and the
gateway write the bytes atomically). Documented in ``docs/exports.md``.

A capture yields :class:`~freecap_core.frames.PoseResults` at the LiDAR rate, each with the
people seen at that instant. :func:`collect_tracks` turns a sequence of them into one
:class:`PersonTrack` per person on a **uniform time grid at the capture rate** (BVH and
AMASS need evenly spaced frames): frames where the person was not reported between their first
and last appearance are filled by interpolation (normalised linear quaternion interpolation per
joint, linear for translation and joints) and flagged in ``PersonTrack.observed``.

Frames: everything is in FreeCap's world (the LiDAR frame, z up, metres), the same as AMASS's
z-up world; ``theta[:, 0]`` is the global orientation taking the y-up SMPL template into it.
"""

from __future__ import annotations

import io
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .bvh import write_bvh
from .errors import ShapeError
from .frames import PoseResults
from .humanoid import MIXAMO_JOINT_NAMES
from .skeleton import NUM_JOINTS, SMPL_JOINT_NAMES, SMPL_PARENTS, template_offsets

#: Version of the JSON motion format written by :func:`motion_json`.
JSON_FORMAT = "freecap.motion"
JSON_VERSION = (1, 0)
NUM_BETAS = 10


@dataclass(frozen=True)
class PersonTrack:
    """One person's motion on a uniform time grid.

    person_id; t (F,) LiDAR-clock seconds, evenly spaced by 1 / fps; theta (F, 24, 3)
    axis-angle radians; trans_m (F, 3) pelvis position, metres world; joints_m (F, 24, 3)
    fused joints, metres world; observed (F,) bool, False where the frame was interpolated;
    height_m and bone_scale (23,) the medians over the observed frames (the solver holds them
    steady; a BVH needs one skeleton); betas (10,) or None when no SMPL model was used;
    sensors: every sensor id that contributed at some frame, sorted.
    """

    person_id: int
    t: np.ndarray
    fps: float
    theta: np.ndarray
    trans_m: np.ndarray
    joints_m: np.ndarray
    observed: np.ndarray
    height_m: float
    bone_scale: np.ndarray
    betas: np.ndarray | None
    sensors: tuple[str, ...]

    @property
    def num_frames(self) -> int:
        return int(len(self.t))

    def offsets_m(self) -> np.ndarray:
        """Rest offsets (24, 3) metres of this person's skeleton (template for height and bone scales)."""
        return template_offsets(self.height_m, self.bone_scale)


def estimate_fps(times: np.ndarray) -> float:
    """Capture rate (Hz) from frame times (N,) seconds: 1 / the median positive interval.

    >>> estimate_fps(np.array([0.0, 0.1, 0.2, 0.4]))
    10.0
    """
    t = np.unique(np.asarray(times, dtype=float))
    if len(t) < 2:
        return 10.0  # a single frame: any rate is right; FreeCap's default LiDAR rate
    return float(np.round(1.0 / np.median(np.diff(t)), 6))


def _fill(values: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Linear interpolation along axis 0 of (F, ...) over the frames where ``known`` is False."""
    if known.all():
        return values
    idx = np.arange(len(values))
    flat = values.reshape(len(values), -1)
    k = np.flatnonzero(known)
    # vectorised over columns: positions between known neighbours
    hi = np.clip(np.searchsorted(k, idx), 1, len(k) - 1) if len(k) > 1 else np.zeros(len(idx), int)
    lo = hi - 1 if len(k) > 1 else hi
    i0, i1 = k[lo], k[hi]
    w = np.where(i1 > i0, (idx - i0) / np.maximum(i1 - i0, 1), 0.0)[:, None]
    out = (1 - w) * flat[i0] + w * flat[i1]
    out[known] = flat[known]
    return out.reshape(values.shape)


def _fill_rotations(theta: np.ndarray, known: np.ndarray) -> np.ndarray:
    """nlerp of axis-angle (F, 24, 3) over the unknown frames (quaternion signs aligned)."""
    if known.all():
        return theta
    f = len(theta)
    q = Rotation.from_rotvec(theta.reshape(-1, 3)).as_quat().reshape(f, NUM_JOINTS, 4)
    # align the sign of each known quaternion with the previous known one, per joint
    k = np.flatnonzero(known)
    qk = q[k]
    dots = np.sum(qk[1:] * qk[:-1], axis=-1)
    flips = np.concatenate([np.ones((1, NUM_JOINTS)), np.where(dots < 0, -1.0, 1.0)], axis=0)
    qk = qk * np.cumprod(flips, axis=0)[..., None]
    q[k] = qk
    q = _fill(q, known)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return Rotation.from_quat(q.reshape(-1, 4)).as_rotvec().reshape(f, NUM_JOINTS, 3)


def collect_tracks(results: Iterable[PoseResults], *, fps: float | None = None) -> dict[int, PersonTrack]:
    """Group pose results by person onto a uniform grid at the capture rate.

    results: PoseResults in any order (sorted by ``t`` here; a repeated ``t`` keeps the last).
    fps: the capture rate (Hz); estimated from the result times when None. A person's grid runs
    from their first to their last appearance. Returns {person_id: PersonTrack}.
    """
    frames = sorted(results, key=lambda r: r.t)
    if fps is None:
        fps = estimate_fps(np.array([r.t for r in frames])) if frames else 10.0
    if not np.isfinite(fps) or fps <= 0:
        raise ShapeError(f"fps: must be > 0 Hz, got {fps!r}")
    per: dict[int, dict[int, object]] = {}
    t0_of: dict[int, float] = {}
    for r in frames:
        for p in r.persons:
            t0_of.setdefault(p.person_id, r.t)
            k = int(round((r.t - t0_of[p.person_id]) * fps))
            per.setdefault(p.person_id, {})[k] = p
    tracks = {}
    for pid, by_k in per.items():
        ks = np.array(sorted(by_k))
        n = int(ks[-1]) + 1
        known = np.zeros(n, bool)
        known[ks] = True
        ps = [by_k[int(k)] for k in ks]
        theta = np.zeros((n, NUM_JOINTS, 3))
        trans = np.zeros((n, 3))
        joints = np.zeros((n, NUM_JOINTS, 3))
        theta[ks] = np.stack([p.theta for p in ps])
        trans[ks] = np.stack([p.trans for p in ps])
        joints[ks] = np.stack([p.joints for p in ps])
        betas = [p.betas for p in ps if p.betas is not None]
        tracks[pid] = PersonTrack(
            person_id=int(pid),
            t=t0_of[pid] + np.arange(n) / fps,
            fps=float(fps),
            theta=_fill_rotations(theta, known),
            trans_m=_fill(trans, known),
            joints_m=_fill(joints, known),
            observed=known,
            height_m=float(np.median([p.height_m for p in ps])),
            bone_scale=np.median(np.stack([p.bone_scale for p in ps]), axis=0),
            betas=np.median(np.stack(betas), axis=0) if betas else None,
            sensors=tuple(sorted({s for p in ps for s in p.sensors})),
        )
    return tracks


def smpl_npz_arrays(track: PersonTrack) -> dict[str, np.ndarray]:
    """AMASS-style arrays of one track (what ``np.savez`` writes into ``.npz``).

    poses (F, 72) axis-angle radians (SMPL-24 order, root first); trans (F, 3) metres, world;
    betas (10,) (zeros when no SMPL model was loaded: then ``betas_valid`` is False and the body
    is FreeCap's template with ``height_m`` and ``bone_scale``); mocap_framerate (); gender
    "neutral"; plus FreeCap extras: joints (F, 24, 3) metres, observed (F,), t (F,) s.

    Note on ``trans``: it is the **pelvis position** (FreeCap's convention). With a real SMPL
    model, AMASS's ``trans`` is the pelvis minus the model's rest pelvis ``J_0(betas)``; the
    extra key ``trans_is_pelvis`` says which one a file holds.
    """
    betas = np.zeros(NUM_BETAS)
    valid = track.betas is not None
    if valid:
        b = np.asarray(track.betas, dtype=float)[:NUM_BETAS]
        betas[: len(b)] = b
    return {
        "poses": track.theta.reshape(track.num_frames, NUM_JOINTS * 3).astype(np.float64),
        "trans": track.trans_m.astype(np.float64),
        "betas": betas,
        "betas_valid": np.array(valid),
        "mocap_framerate": np.array(float(track.fps)),
        "gender": np.array("neutral"),
        "trans_is_pelvis": np.array(True),
        "joints": track.joints_m.astype(np.float64),
        "observed": track.observed.copy(),
        "t": track.t.astype(np.float64),
        "height_m": np.array(track.height_m),
        "bone_scale": track.bone_scale.astype(np.float64),
        "person_id": np.array(track.person_id),
        "note": np.array(
            "FreeCap export: poses/trans in the z-up LiDAR world, metres; trans is the pelvis position. "
            + ("betas from the user's SMPL model." if valid else
               "No SMPL model was loaded: betas are zeros; the body is FreeCap's template (height_m, bone_scale).")
        ),
    }


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """The ``.npz`` file (compressed) holding ``arrays``, as bytes."""
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def motion_json(track: PersonTrack, *, decimals: int = 5) -> dict:
    """A JSON-ready dict of one track (format ``freecap.motion`` 1.0, see docs/exports.md).

    Lengths in metres, angles in radians, times in seconds; values rounded to ``decimals``.
    """
    def r(a):
        return np.round(np.asarray(a, dtype=float), decimals).tolist()

    return {
        "format": JSON_FORMAT,
        "version": list(JSON_VERSION),
        "person_id": track.person_id,
        "frame": "world: LiDAR frame, z up, metres",
        "fps": track.fps,
        "joint_names": list(SMPL_JOINT_NAMES),
        "parents": SMPL_PARENTS.tolist(),
        "height_m": round(track.height_m, decimals),
        "bone_scale": r(track.bone_scale),
        "offsets_m": r(track.offsets_m()),
        "betas": None if track.betas is None else r(track.betas),
        "sensors": list(track.sensors),
        "t": r(track.t),
        "observed": track.observed.astype(bool).tolist(),
        "theta": r(track.theta),
        "trans_m": r(track.trans_m),
        "joints_m": r(track.joints_m),
    }


#: BVH skeleton naming: SMPL's joint names or a Mixamo/Unity humanoid's (``docs/exports.md``).
BVH_SKELETONS = {"smpl": SMPL_JOINT_NAMES, "humanoid": MIXAMO_JOINT_NAMES}


def track_bvh(track: PersonTrack, *, units: str = "cm", skeleton: str = "smpl") -> str:
    """BVH text of one track (``freecap_core.bvh`` axis convention, ``units`` "cm" or "m").

    skeleton: "smpl" (SMPL joint names) or "humanoid" (Mixamo names, ``mixamorig:Hips`` ...; the same
    tree, T-pose rest and y-up axes, so Blender, Unity and Unreal retarget it without hand mapping).
    """
    if skeleton not in BVH_SKELETONS:
        raise ShapeError(f"skeleton {skeleton!r}: use one of {sorted(BVH_SKELETONS)}")
    return write_bvh(
        theta=track.theta, trans_m=track.trans_m, offsets_m=track.offsets_m(),
        frame_time_s=1.0 / track.fps, units=units, height_m=track.height_m, joint_names=BVH_SKELETONS[skeleton],
    )


def export_bytes(track: PersonTrack, fmt: str, *, units: str = "cm", skeleton: str = "smpl") -> bytes:
    """One track in ``fmt`` ("bvh", "smpl" -> .npz, "json") as the file's bytes (``skeleton``: BVH only)."""
    import json

    if fmt == "bvh":
        return track_bvh(track, units=units, skeleton=skeleton).encode("ascii")
    if fmt in ("smpl", "npz"):
        return npz_bytes(smpl_npz_arrays(track))
    if fmt == "json":
        return json.dumps(motion_json(track), separators=(",", ":")).encode("utf-8")
    raise ShapeError(f"format {fmt!r}: use one of bvh, smpl, json")


#: File suffix of each export format.
SUFFIX = {"bvh": ".bvh", "smpl": ".npz", "npz": ".npz", "json": ".json"}

__all__ = [
    "PersonTrack", "collect_tracks", "estimate_fps", "smpl_npz_arrays", "npz_bytes", "motion_json",
    "track_bvh", "export_bytes", "SUFFIX", "BVH_SKELETONS",
]
