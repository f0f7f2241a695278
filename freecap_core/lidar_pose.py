"""3D keypoints from a person's LiDAR points: a pluggable ONNX pose model, and its training scans.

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
``LidarSweep -> LidarPersons``.

The second half of this module is the **scan simulator** that makes our model's training and
test data (and the tests' scenes): bodies as spheres swept along the SMPL bones
(:func:`body_spheres`), ray-cast by a multi-beam spinning LiDAR at the origin
(:func:`scan_spheres`), plus a random pose generator (:func:`random_body_pose`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import ModelError, ShapeError
from .frames import LidarPersons, LidarSweep
from .kinematics import forward_kinematics, heading_orientation, rotvec_to_matrix
from .lidar_people import LidarPeople, PeopleConfig, PeopleFrame, denormalise_points
from .skeleton import NUM_JOINTS, SMPL_JOINT_INDEX, SMPL_PARENTS, template_offsets

DEFAULT_MODEL_PATH = Path(__file__).with_name("models") / "lidar_pose.onnx"


# ===================================================================== the estimator
class LidarPoseEstimator:
    """Runs a point-cloud pose model (see the module docstring for its contract).

    ``model_path=None`` loads the committed default ``freecap_core/models/lidar_pose.onnx``.
    Raises :class:`~freecap_core.errors.ModelError` when the file is missing, is not ONNX, or
    has the wrong input/output layout.
    """

    def __init__(self, model_path: str | Path | None = None, *, threads: int = 1):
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
        self.path = path

    def predict(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Normalised points (B, N, 3) metres -> joints (B, 24, 3) metres, same frame; body_pose (B, 24, 3) or None."""
        p = np.ascontiguousarray(points, dtype=np.float32)
        if p.ndim != 3 or p.shape[2] != 3 or p.shape[1] != self.num_points:
            raise ShapeError(f"points: expected (B, {self.num_points}, 3), got {p.shape}")
        if len(p) == 0:
            return np.zeros((0, NUM_JOINTS, 3)), None
        names = [self.joints_output] + ([self.body_pose_output] if self.body_pose_output else [])
        out = self._sess.run(names, {self.input_name: p})
        joints = np.asarray(out[0], dtype=np.float64).reshape(len(p), NUM_JOINTS, 3)
        body = np.asarray(out[1], dtype=np.float64).reshape(len(p), NUM_JOINTS, 3) if len(out) > 1 else None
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


class LidarPersonsStage:
    """``LidarSweep -> LidarPersons``: segmentation + tracking + the pose model, per sensor.

    ``last_frame`` keeps the latest :class:`PeopleFrame` (per-point labels for benchmarks);
    ``stats`` merges the segmenter's counters with ``persons`` (estimates made).
    """

    def __init__(self, estimator: LidarPoseEstimator | None = None, people_config: PeopleConfig | None = None):
        self.estimator = estimator or LidarPoseEstimator()
        cfg = people_config or PeopleConfig(num_points=self.estimator.num_points)
        self.people = LidarPeople(cfg)
        self.last_frame: PeopleFrame | None = None
        self._persons = 0

    def process(self, sweep: LidarSweep) -> LidarPersons:
        frame = self.people.process(sweep)
        self.last_frame = frame
        self._persons += frame.num_persons
        return self.estimator.persons(frame)

    @property
    def stats(self) -> dict:
        return {**self.people.stats, "persons": self._persons}


# ===================================================================== scan simulator
#: Body volume: per bone (by child joint) the radius at its parent end and child end as a
#: fraction of body height, and how many spheres sweep it. Anthropometric girths (Winter 2009
#: segment dimensions); the chest and pelvis get extra lateral spheres below.
_BONE_RADII_PER_H = {
    "left_hip": (0.055, 0.060, 2), "right_hip": (0.055, 0.060, 2),
    "spine1": (0.080, 0.075, 2), "left_knee": (0.050, 0.034, 5), "right_knee": (0.050, 0.034, 5),
    "spine2": (0.075, 0.078, 2), "left_ankle": (0.032, 0.024, 5), "right_ankle": (0.032, 0.024, 5),
    "spine3": (0.078, 0.080, 2), "left_foot": (0.024, 0.022, 3), "right_foot": (0.024, 0.022, 3),
    "neck": (0.065, 0.032, 3), "left_collar": (0.045, 0.045, 2), "right_collar": (0.045, 0.045, 2),
    "head": (0.032, 0.058, 3), "left_shoulder": (0.045, 0.040, 2), "right_shoulder": (0.045, 0.040, 2),
    "left_elbow": (0.028, 0.022, 4), "right_elbow": (0.028, 0.022, 4),
    "left_wrist": (0.021, 0.018, 4), "right_wrist": (0.021, 0.018, 4),
    "left_hand": (0.018, 0.022, 2), "right_hand": (0.018, 0.022, 2),
}


def _sphere_layout():
    par, chi, frac, r0, r1 = [], [], [], [], []
    for name, (a, b, k) in _BONE_RADII_PER_H.items():
        j = SMPL_JOINT_INDEX[name]
        for f in np.linspace(0.0, 1.0, k):
            par.append(SMPL_PARENTS[j])
            chi.append(j)
            frac.append(f)
            r0.append(a)
            r1.append(b)
    f = np.array(frac)
    return np.array(par), np.array(chi), f, (1 - f) * np.array(r0) + f * np.array(r1)


_SPH_PARENT, _SPH_CHILD, _SPH_FRAC, _SPH_R = _sphere_layout()


def body_spheres(joints: np.ndarray, height_m, girth=1.0) -> tuple[np.ndarray, np.ndarray]:
    """Sphere-swept body volume: joints (P, 24, 3) metres -> centres (P, S, 3), radii (P, S) metres.

    Radii scale with ``height_m`` (P,) and a build factor ``girth`` (P,) (1 = average). The head
    joint sits at the skull's base; its sweep extends along the neck->head direction.
    """
    j = np.asarray(joints, dtype=float)
    h = np.broadcast_to(np.asarray(height_m, float), j.shape[:1])
    g = np.broadcast_to(np.asarray(girth, float), j.shape[:1])
    a, b = j[:, _SPH_PARENT], j[:, _SPH_CHILD]
    # the head joint is mid-skull in height: extend the head sweep up to the crown
    head = _SPH_CHILD == SMPL_JOINT_INDEX["head"]
    b = b.copy()
    b[:, head] = a[:, head] + (b[:, head] - a[:, head]) * 1.9
    centres = a + (b - a) * _SPH_FRAC[None, :, None]
    radii = _SPH_R[None, :] * (h * g)[:, None]
    # chest and pelvis are wider than deep: add lateral spheres between the collars and hips
    extra_c = np.concatenate([
        0.5 * (j[:, [13, 14]] + j[:, [9, 9]]),
        0.5 * (j[:, [1, 2]] + j[:, [0, 0]]),
        0.5 * (j[:, [13, 14]] + j[:, [1, 2]]),
    ], axis=1)
    extra_r = np.repeat(np.array([[0.060, 0.060, 0.062, 0.062, 0.058, 0.058]]), len(j), 0) * (h * g)[:, None]
    return np.concatenate([centres, extra_c], 1), np.concatenate([radii, extra_r], 1)


#: Default vertical fields of view (deg) per beam count (Velodyne VLP-16 / VLP-32C / HDL-64 / Ouster OS1-128 like).
BEAM_VFOV_DEG = {16: (-15.0, 15.0), 32: (-25.0, 15.0), 64: (-24.9, 2.0), 128: (-22.5, 22.5)}


@dataclass(frozen=True)
class ScanConfig:
    """A spinning multi-beam LiDAR at the origin: beams evenly over ``vfov_deg``, one column
    per ``azimuth_res_deg``; Gaussian range noise ``range_noise_m``; each return lost with
    probability ``dropout``."""

    beams: int = 32
    vfov_deg: tuple[float, float] | None = None
    azimuth_res_deg: float = 0.2
    range_noise_m: float = 0.02
    dropout: float = 0.03
    max_range_m: float = 100.0

    @property
    def elevations_rad(self) -> np.ndarray:
        lo, hi = self.vfov_deg if self.vfov_deg is not None else BEAM_VFOV_DEG.get(self.beams, (-25.0, 15.0))
        return np.deg2rad(np.linspace(lo, hi, self.beams))


def scan_spheres(centres: np.ndarray, radii: np.ndarray, *, ground_z_m: float | None, config: ScanConfig,
                 rng: np.random.Generator, full_ground: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast people (spheres ``centres`` (P, S, 3), ``radii`` (P, S)) and the ground plane.

    Each person is traced only with the rays inside its angular window (azimuth and
    elevation); the ground (``z = ground_z_m``, None for none) with every ray of the people's
    columns, or every ray of the sweep with ``full_ground``. Returns ``points (M, 4)`` float32
    x, y, z, intensity and ``labels (M,)`` int64: person index or -1 (ground). The nearest hit
    of each ray wins, so people occlude each other.
    """
    c = np.asarray(centres, float)
    r = np.asarray(radii, float)
    elev = config.elevations_rad
    B = len(elev)
    res = np.deg2rad(config.azimuth_res_deg)
    ncol = int(round(2 * np.pi / res))
    ids, ts, owners = [], [], []
    person_cols = []
    for p in range(len(c)):  # a few people per scene; everything inside is vectorised
        rng_xy = np.maximum(np.hypot(c[p, :, 0], c[p, :, 1]), 1e-3)
        az = np.arctan2(c[p, :, 1], c[p, :, 0])
        half = np.arcsin(np.clip(r[p] / np.maximum(np.linalg.norm(c[p], axis=1), 1e-3), 0, 1))
        rel = np.angle(np.exp(1j * (az - az[0])))
        col = np.arange(int(np.floor((az[0] + (rel - half).min()) / res)),
                        int(np.ceil((az[0] + (rel + half).max()) / res)) + 1) % ncol
        el = np.arctan2(c[p, :, 2], rng_xy)
        beams = np.flatnonzero((elev >= (el - half).min()) & (elev <= (el + half).max()))
        person_cols.append(col)
        if len(beams) == 0 or len(col) == 0:
            continue
        azc = col * res
        ce, se = np.cos(elev[beams]), np.sin(elev[beams])
        d = np.stack([ce[None, :] * np.cos(azc)[:, None], ce[None, :] * np.sin(azc)[:, None],
                      np.broadcast_to(se[None, :], (len(col), len(beams)))], -1).reshape(-1, 3)
        b = d @ c[p].T  # (R, S): distance along each ray to each centre's foot point
        disc = b * b - (np.sum(c[p] ** 2, 1) - r[p] ** 2)[None, :]
        th = np.where(disc >= 0, b - np.sqrt(np.maximum(disc, 0)), np.inf)
        th = np.where(th > 0.05, th, np.inf).min(axis=1)
        ok = np.isfinite(th)
        ids.append((col[:, None] * B + beams[None, :]).reshape(-1)[ok])
        ts.append(th[ok])
        owners.append(np.full(int(ok.sum()), p))
    if ground_z_m is not None:
        gcols = np.arange(ncol) if full_ground else (np.unique(np.concatenate(person_cols)) if person_cols
                                                      else np.zeros(0, int))
        down = np.flatnonzero(elev < -1e-6)
        gid = (gcols[:, None] * B + down[None, :]).reshape(-1)
        tg = np.broadcast_to(ground_z_m / np.sin(elev[down])[None, :], (len(gcols), len(down))).reshape(-1)
        ids.append(gid)
        ts.append(tg)
        owners.append(np.full(len(gid), -1))
    if not ids:
        return np.zeros((0, 4), np.float32), np.zeros(0, np.int64)
    ids, ts, owners = np.concatenate(ids), np.concatenate(ts), np.concatenate(owners)
    order = np.lexsort((ts, ids))
    first = np.r_[True, ids[order][1:] != ids[order][:-1]]
    sel = order[first]
    ids, ts, owners = ids[sel], ts[sel], owners[sel]
    keep = (ts < config.max_range_m) & (rng.random(len(ids)) >= config.dropout)
    ids, ts, owners = ids[keep], ts[keep], owners[keep]
    t = ts + rng.normal(0.0, config.range_noise_m, len(ts))
    azc, el = (ids // B) * res, elev[ids % B]
    xyz = np.c_[np.cos(el) * np.cos(azc), np.cos(el) * np.sin(azc), np.sin(el)] * t[:, None]
    inten = np.where(owners >= 0, 40.0, 10.0) + rng.uniform(0, 20, len(t))
    return np.c_[xyz, inten].astype(np.float32), owners.astype(np.int64)


def random_body_pose(rng: np.random.Generator, n: int, *, kinds=("walk", "stand", "gesture", "crouch", "random")):
    """``n`` random body poses (n, 24, 3) axis-angle (radians), global orientation zero (y-up template).

    Mixes a walking gait at a random phase, upright standing, arm gestures, crouching/bending and
    random joint angles inside anatomical ranges. SMPL template axes: +y up, facing +z, left at
    +x (hip flexion forward = negative x rotation, knee flexion positive x, left shoulder
    lowering negative z, left elbow flexion negative y; mirrored on the right).
    """
    th = np.zeros((n, NUM_JOINTS, 3))
    kind = rng.choice(len(kinds), n)
    J = SMPL_JOINT_INDEX
    u = lambda lo, hi, m=n: rng.uniform(lo, hi, m)  # noqa: E731
    # arms down to the side by default (T-pose is rare in real life)
    th[:, J["left_shoulder"], 2] = u(-1.45, -0.9)
    th[:, J["right_shoulder"], 2] = u(0.9, 1.45)
    th[:, J["left_elbow"], 1] = u(-0.5, 0.0)
    th[:, J["right_elbow"], 1] = u(0.0, 0.5)
    for ki, name in enumerate(kinds):
        m = np.flatnonzero(kind == ki)
        k = len(m)
        if k == 0:
            continue
        if name == "walk":
            ph = rng.uniform(0, 2 * np.pi, k)
            amp = rng.uniform(0.25, 0.55, k)
            s = np.sin(ph)
            th[m, J["left_hip"], 0] = -amp * s
            th[m, J["right_hip"], 0] = amp * s
            th[m, J["left_knee"], 0] = amp * 1.4 * np.maximum(0, np.sin(ph + 1.2)) + 0.05
            th[m, J["right_knee"], 0] = amp * 1.4 * np.maximum(0, np.sin(ph + 1.2 + np.pi)) + 0.05
            th[m, J["left_shoulder"], 1] = -0.6 * amp * s * -1
            th[m, J["right_shoulder"], 1] = -0.6 * amp * s
            th[m, J["left_elbow"], 1] = -rng.uniform(0.1, 0.8, k)
            th[m, J["right_elbow"], 1] = rng.uniform(0.1, 0.8, k)
            th[m, J["spine1"], 0] = rng.uniform(0.0, 0.15, k)
        elif name == "gesture":
            th[m, J["left_shoulder"], 2] = u(-1.5, 1.3, k)
            th[m, J["right_shoulder"], 2] = u(-1.3, 1.5, k)
            th[m, J["left_shoulder"], 1] = u(-1.4, 0.4, k)
            th[m, J["right_shoulder"], 1] = u(-0.4, 1.4, k)
            th[m, J["left_elbow"], 1] = u(-2.3, 0.0, k)
            th[m, J["right_elbow"], 1] = u(0.0, 2.3, k)
            th[m, J["left_hip"], 2] = u(-0.05, 0.35, k)
            th[m, J["right_hip"], 2] = u(-0.35, 0.05, k)
        elif name == "crouch":
            f = rng.uniform(0.2, 1.0, k)
            th[m, J["left_hip"], 0] = -1.6 * f + u(-0.2, 0.2, k)
            th[m, J["right_hip"], 0] = -1.6 * f + u(-0.2, 0.2, k)
            th[m, J["left_knee"], 0] = 2.0 * f * u(0.3, 1.0, k)
            th[m, J["right_knee"], 0] = 2.0 * f * u(0.3, 1.0, k)
            th[m, J["spine1"], 0] = u(0.0, 0.6, k)
            th[m, J["spine2"], 0] = u(0.0, 0.3, k)
        elif name == "random":
            th[m, J["left_hip"]] = np.c_[u(-1.6, 0.4, k), u(-0.4, 0.4, k), u(-0.1, 0.6, k)]
            th[m, J["right_hip"]] = np.c_[u(-1.6, 0.4, k), u(-0.4, 0.4, k), u(-0.6, 0.1, k)]
            th[m, J["left_knee"], 0] = u(0.0, 2.2, k)
            th[m, J["right_knee"], 0] = u(0.0, 2.2, k)
            th[m, J["left_shoulder"]] = np.c_[u(-0.6, 0.6, k), u(-1.5, 0.8, k), u(-1.5, 1.2, k)]
            th[m, J["right_shoulder"]] = np.c_[u(-0.6, 0.6, k), u(-0.8, 1.5, k), u(-1.2, 1.5, k)]
            th[m, J["left_elbow"], 1] = u(-2.4, 0.0, k)
            th[m, J["right_elbow"], 1] = u(0.0, 2.4, k)
            for sp in ("spine1", "spine2", "spine3"):
                th[m, J[sp]] = np.c_[u(-0.15, 0.4, k), u(-0.3, 0.3, k), u(-0.2, 0.2, k)]
            th[m, J["neck"]] = np.c_[u(-0.3, 0.5, k), u(-0.6, 0.6, k), u(-0.3, 0.3, k)]
    # small variation everywhere (spine twist, ankles, wrists, head)
    for jn, s in (("spine3", 0.08), ("head", 0.15), ("left_ankle", 0.15), ("right_ankle", 0.15),
                  ("left_wrist", 0.3), ("right_wrist", 0.3), ("left_collar", 0.08), ("right_collar", 0.08)):
        th[:, J[jn]] += rng.normal(0, s, (n, 3))
    return th


def posed_people(rng: np.random.Generator, n: int, *, ground_z_m: float, positions_xy: np.ndarray,
                 heights_m: np.ndarray | None = None, yaw_rad: np.ndarray | None = None, kinds=None):
    """``n`` people standing on the ground at ``positions_xy`` (n, 2): returns joints (n, 24, 3)
    world metres, theta (n, 24, 3) (θ[0] the world orientation), heights (n,).

    The pelvis height is set so the lowest foot/ankle joint clears the ground by the foot's
    radius (people stand on the ground, also when crouching).
    """
    heights = rng.uniform(1.5, 1.95, n) if heights_m is None else np.asarray(heights_m, float)
    yaw = rng.uniform(-np.pi, np.pi, n) if yaw_rad is None else np.asarray(yaw_rad, float)
    theta = random_body_pose(rng, n, **({} if kinds is None else {"kinds": kinds}))
    theta[:, 0] = heading_orientation(yaw)
    # a little whole-body lean
    lean = rotvec_to_matrix(np.c_[rng.normal(0, 0.04, (n, 2)), np.zeros(n)])
    from scipy.spatial.transform import Rotation

    theta[:, 0] = Rotation.from_matrix(lean @ rotvec_to_matrix(theta[:, 0])).as_rotvec()
    off = template_offsets(heights)
    j0 = forward_kinematics(theta, np.zeros((n, 3)), off)
    foot = j0[:, [7, 8, 10, 11], 2].min(1) - 0.025 * heights
    root = np.c_[positions_xy, ground_z_m - foot]
    return j0 + root[:, None, :], theta, heights


def person_points(scan_points: np.ndarray, labels: np.ndarray, person: int, ground_z_m: float,
                  ground_threshold_m: float = 0.08) -> np.ndarray:
    """The returns of one person (M, 3) above ``ground_threshold_m`` over the ground, as the
    segmenter (:class:`LidarPeople`) keeps them."""
    sel = (labels == person) & (scan_points[:, 2] - ground_z_m > ground_threshold_m)
    return scan_points[sel, :3].astype(np.float64)


__all__ = ["LidarPoseEstimator", "LidarPersonsStage", "DEFAULT_MODEL_PATH", "ScanConfig", "BEAM_VFOV_DEG",
           "body_spheres", "scan_spheres", "random_body_pose", "posed_people", "person_points"]
