"""3D keypoints from a person's LiDAR points: a pluggable ONNX pose model and the LiDAR persons stage.

Model contract (any ONNX file that follows it drops in, e.g. an exported LiveHPS-like model):

- input ``points``: float32 ``(B, N, 3)``, metres, one person per row, normalised by
  :func:`freecap_core.lidar_people.normalise_points`: farthest-point samples of the person's
  points minus their centroid (mean of the person's points), rotated about z by ``-yaw`` where
  ``yaw = atan2(cy, cx)`` is the centroid's azimuth from the sensor (the sensor lies towards -x),
  z up. Points within ``ground_threshold_m`` (0.08 m) of the ground are not among them.
- output ``joints``: float32 ``(B, 24, 3)``, metres, SMPL-24 order, in that same normalised frame;
  optional output ``body_pose``: float32 ``(B, 24, 3)`` local axis-angle (radians).
- a sidecar ``<model>.json`` (optional) may give ``num_points`` (default 256) and
  ``input_name``/``joints_output``/``body_pose_output``; ours also records its training
  configuration and test figures.

:class:`LidarPoseEstimator` runs such a model with onnxruntime on the CPU (one intra-op thread
by default, as the live services run one estimator per core); :class:`LidarPersonsStage`
chains :class:`freecap_core.lidar_people.LidarPeople` and the estimator:
``LidarSweep -> LidarPersons``, keeping each track's front/back facing consistent
(:class:`FacingConfig`, :func:`front_back_flip`).

The training and test scans of our model come from :mod:`freecap_core.lidar_scan_sim`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .errors import ModelError, ShapeError
from .frames import LidarPersons, LidarSweep
from .lidar_people import LidarPeople, PeopleConfig, PeopleFrame, denormalise_points
from .skeleton import NUM_JOINTS, SMPL_MIRROR

DEFAULT_MODEL_PATH = Path(__file__).with_name("models") / "lidar_pose.onnx"


# ===================================================================== the estimator
class LidarPoseEstimator:
    """Runs a point-cloud pose model (see the module docstring for its contract).

    ``model_path=None`` loads the committed default ``freecap_core/models/lidar_pose.onnx``.
    Raises :class:`~freecap_core.errors.ModelError` when the file is missing, is not ONNX, or
    has the wrong input/output layout.
    """

    def __init__(self, model_path: str | Path | None = None, *, threads: int = 1, mirror_average: bool | None = None):
        import onnxruntime as ort

        path = Path(model_path) if model_path is not None else DEFAULT_MODEL_PATH
        if not path.is_file():
            raise ModelError(f"lidar pose model {path} not found; pass model_path= or retrain with "
                             "`python training/train_lidar_pose.py`")
        meta_path = path.with_suffix(".json")
        self.metadata: dict = {}
        if meta_path.is_file():
            try:
                self.metadata = json.loads(meta_path.read_text())
            except ValueError as exc:
                raise ModelError(f"{meta_path}: not valid JSON ({exc})") from None
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = int(threads)
        opts.inter_op_num_threads = 1
        try:
            self._sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types
            raise ModelError(f"{path}: onnxruntime cannot load it ({exc})") from None
        inputs = self._sess.get_inputs()
        outputs = {o.name: o for o in self._sess.get_outputs()}
        self.input_name = self.metadata.get("input_name", inputs[0].name)
        self.joints_output = self.metadata.get("joints_output", "joints" if "joints" in outputs else
                                               self._sess.get_outputs()[0].name)
        self.body_pose_output = self.metadata.get("body_pose_output", "body_pose" if "body_pose" in outputs else None)
        shape = inputs[0].shape
        if len(shape) != 3 or shape[2] not in (3, "3"):
            raise ModelError(f"{path}: input {inputs[0].name} has shape {shape}, the contract is (B, N, 3)")
        n = shape[1] if isinstance(shape[1], int) else None
        self.num_points = int(self.metadata.get("num_points", n or 256))
        #: test-time mirror averaging (see :meth:`predict`); the sidecar's ``test_time_mirror`` by default
        self.mirror_average = bool(self.metadata.get("test_time_mirror", False) if mirror_average is None
                                   else mirror_average)
        self.path = path

    def predict(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Normalised points (B, N, 3) metres -> joints (B, 24, 3) metres, same frame; body_pose (B, 24, 3) or None.

        With ``mirror_average`` the model also sees the left/right mirror image of each person
        (``y -> -y``; the sensor stays at -x), its answer is mirrored back (``y -> -y``, left and
        right joints swapped) and the two are averaged; when the two disagree on which way the
        person faces (front/back), the mirrored answer is first turned to the direct one's
        facing (:func:`front_back_flip`). body_pose then comes from the direct pass only.
        """
        p = np.ascontiguousarray(points, dtype=np.float32)
        if p.ndim != 3 or p.shape[2] != 3 or p.shape[1] != self.num_points:
            raise ShapeError(f"points: expected (B, {self.num_points}, 3), got {p.shape}")
        B = len(p)
        if B == 0:
            return np.zeros((0, NUM_JOINTS, 3)), None
        if self.mirror_average:
            p = np.concatenate([p, p * np.array([1.0, -1.0, 1.0], np.float32)])
        names = [self.joints_output] + ([self.body_pose_output] if self.body_pose_output else [])
        out = self._sess.run(names, {self.input_name: p})
        joints = np.asarray(out[0], dtype=np.float64).reshape(len(p), NUM_JOINTS, 3)
        body = np.asarray(out[1], dtype=np.float64).reshape(len(p), NUM_JOINTS, 3)[:B] if len(out) > 1 else None
        if self.mirror_average:
            direct, mirrored = joints[:B], joints[B:][:, SMPL_MIRROR] * np.array([1.0, -1.0, 1.0])
            disagree = np.sum(body_facing_xy(direct) * body_facing_xy(mirrored), axis=-1) < 0.0
            mirrored[disagree] = front_back_flip(mirrored[disagree])
            joints = 0.5 * (direct + mirrored)
        return joints, body

    def persons(self, frame: PeopleFrame) -> LidarPersons:
        """People found by :class:`LidarPeople` -> :class:`LidarPersons` (joints in the world frame).

        Confidence is a per-person figure from its point count, ``n / (n + 40)``, the same for all
        joints (the model gives no per-joint uncertainty).
        """
        if frame.points.shape[1] != self.num_points:
            raise ShapeError(f"PeopleFrame has {frame.points.shape[1]} points per person, the model wants "
                             f"{self.num_points}; set PeopleConfig(num_points={self.num_points})")
        local, body = self.predict(frame.points)
        joints = denormalise_points(local, frame.centroids, frame.yaw_rad) if len(local) else local
        n = frame.num_raw_points.astype(float)
        conf = np.repeat((n / (n + 40.0))[:, None], NUM_JOINTS, axis=1)
        return LidarPersons(frame.sensor_id, frame.t, frame.seq, frame.track_ids, joints, conf, frame.centroids,
                            body)


def body_facing_xy(joints: np.ndarray) -> np.ndarray:
    """Which way a body faces: joints (..., 24, 3) metres, z up -> unit forward (..., 2) in x/y.

    Forward is ``left x up`` with ``left`` the sum of the right->left hip and shoulder vectors
    projected on the ground plane (a zero vector when the body is degenerate).
    """
    j = np.asarray(joints, float)
    left = (j[..., 1, :2] - j[..., 2, :2]) + (j[..., 16, :2] - j[..., 17, :2])
    fwd = np.stack([left[..., 1], -left[..., 0]], axis=-1)
    n = np.linalg.norm(fwd, axis=-1, keepdims=True)
    return np.where(n > 1e-9, fwd / np.maximum(n, 1e-9), 0.0)


def front_back_flip(joints: np.ndarray) -> np.ndarray:
    """The other answer of a one-sided scan: joints (..., 24, 3) -> the body facing the other way.

    Reflects the joints in the vertical plane through the pelvis across the facing direction
    (:func:`body_facing_xy`) and swaps left and right, so the result is a real body (not a
    mirror image) whose front is where the back was. Applying it twice gives the input back.
    """
    j = np.asarray(joints, float)
    f = body_facing_xy(j)
    d = np.sum((j[..., :2] - j[..., :1, :2]) * f[..., None, :], axis=-1)
    out = j.copy()
    out[..., :2] -= 2.0 * d[..., None] * f[..., None, :]
    return out[..., SMPL_MIRROR, :]


def front_back_flip_body_pose(body_pose: np.ndarray) -> np.ndarray:
    """Local axis-angle pose (..., 24, 3) of the body turned round: the local rotations mirrored
    left/right (template x = 0 plane), the global orientation (row 0) turned by pi about the
    vertical (world z). Its joints are :func:`front_back_flip`'s exactly when the hips and
    shoulders face the pelvis's way (an upright pelvis, no spine or collar turn), else nearly."""
    from scipy.spatial.transform import Rotation

    bp = np.asarray(body_pose, float)
    out = bp[..., SMPL_MIRROR, :] * np.array([1.0, -1.0, -1.0])
    root = Rotation.from_rotvec(bp[..., 0, :].reshape(-1, 3))
    out[..., 0, :] = (Rotation.from_rotvec([0.0, 0.0, np.pi]) * root).as_rotvec().reshape(bp[..., 0, :].shape)
    return out


@dataclass(frozen=True)
class FacingConfig:
    """Per-track front/back consistency of :class:`LidarPersonsStage`.

    A one-sided scan often fits the body facing either way (the front/back ambiguity); people
    walk forwards, and which way someone faces changes slowly once they stand. Each track
    keeps a facing evidence vector F (world x/y, units: seconds of evidence):

    - walking (track speed >= ``walk_speed_mps``): a prediction facing against the velocity
      (cosine below ``flip_below``) is turned round (:func:`front_back_flip`), and F is set to
      ``walk_weight`` along the velocity;
    - otherwise F decays with time constant ``memory_s``, a prediction whose facing has a
      cosine below ``flip_below`` with F is turned round once ``|F| >= min_evidence``, and a
      prediction that agrees (or no F yet) adds ``model_weight`` per second of its own facing.
      So a person who walked and stopped keeps their walking facing until the model has
      disagreed for long enough for F to decay (about ``memory_s * ln(walk_weight /
      min_evidence)``, 18 s; someone who turns round on the spot is wrong that long), and a
      person never seen walking keeps the model's majority facing (no flicker).

    Tracks unseen for ``forget_after_s`` are forgotten.
    """

    enabled: bool = True
    walk_speed_mps: float = 0.6
    walk_weight: float = 3.0
    model_weight: float = 0.5
    memory_s: float = 10.0
    min_evidence: float = 0.5
    flip_below: float = -0.3
    forget_after_s: float = 5.0


class LidarPersonsStage:
    """``LidarSweep -> LidarPersons``: segmentation + tracking + the pose model, per sensor,
    with per-track front/back consistency (:class:`FacingConfig`).

    ``last_frame`` keeps the latest :class:`PeopleFrame` (per-point labels for benchmarks);
    ``stats`` merges the segmenter's counters with ``persons`` (estimates made) and
    ``facing_flips`` (predictions turned round by the track's facing).
    """

    def __init__(self, estimator: LidarPoseEstimator | None = None, people_config: PeopleConfig | None = None,
                 facing: FacingConfig | None = None):
        self.estimator = estimator or LidarPoseEstimator()
        cfg = people_config or PeopleConfig(num_points=self.estimator.num_points)
        self.people = LidarPeople(cfg)
        self.facing = facing or FacingConfig()
        self.last_frame: PeopleFrame | None = None
        self._persons = 0
        self._flips = 0
        self._facing_state: dict[int, tuple[np.ndarray, float]] = {}

    def process(self, sweep: LidarSweep) -> LidarPersons:
        frame = self.people.process(sweep)
        self.last_frame = frame
        self._persons += frame.num_persons
        return self.resolve_facing(frame, self.estimator.persons(frame))

    def resolve_facing(self, frame: PeopleFrame, persons: LidarPersons) -> LidarPersons:
        """Apply the per-track facing consistency to one sweep's estimates (updates the tracks' state)."""
        cfg = self.facing
        t = float(frame.t)
        self._facing_state = {k: v for k, v in self._facing_state.items() if t - v[1] <= cfg.forget_after_s}
        if not cfg.enabled or persons.num_persons == 0:
            return persons
        fwd = body_facing_xy(persons.joints)
        vel = frame.velocities_xy if frame.velocities_xy is not None else np.zeros((persons.num_persons, 2))
        speed = np.linalg.norm(vel, axis=1)
        flip = np.zeros(persons.num_persons, bool)
        for i, tid in enumerate(persons.track_ids.tolist()):  # a handful of people; state is per track
            F, t_last = self._facing_state.get(tid, (np.zeros(2), t - 0.1))
            dt = float(np.clip(t - t_last, 0.02, 0.5))
            if speed[i] >= cfg.walk_speed_mps:
                ref = vel[i] / speed[i]
                flip[i] = float(fwd[i] @ ref) < cfg.flip_below
                self._facing_state[tid] = (cfg.walk_weight * ref, t)
                continue
            F = F * np.exp(-max(t - t_last, 0.0) / cfg.memory_s)
            nF = float(np.linalg.norm(F))
            if nF >= cfg.min_evidence and float(fwd[i] @ F) / nF < cfg.flip_below:
                flip[i] = True
            else:
                F = F + cfg.model_weight * dt * fwd[i]
            self._facing_state[tid] = (F, t)
        if not flip.any():
            return persons
        self._flips += int(flip.sum())
        joints = persons.joints.copy()
        joints[flip] = front_back_flip(joints[flip])
        body = persons.body_pose
        if body is not None:
            body = body.copy()
            body[flip] = front_back_flip_body_pose(body[flip])
        return replace(persons, joints=joints, body_pose=body)

    @property
    def stats(self) -> dict:
        return {**self.people.stats, "persons": self._persons, "facing_flips": self._flips}


__all__ = ["LidarPoseEstimator", "LidarPersonsStage", "FacingConfig", "body_facing_xy", "front_back_flip",
           "front_back_flip_body_pose", "DEFAULT_MODEL_PATH"]
