"""The scan simulator behind the LiDAR pose model's training and test data (and the tests' scenes).

Bodies are spheres swept along the SMPL bones (:func:`body_spheres`), ray-cast by a multi-beam
spinning LiDAR (:class:`ScanConfig`) or a solid-state rosette scanner (:class:`RosetteScanConfig`) at
the origin (:func:`scan_spheres`), posed by a random pose
generator (:func:`random_body_pose`, :func:`posed_people`). Metres, LiDAR/world frame (z up).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import ShapeError
from .geometry import rotvec_to_matrix_scipy
from .kinematics import forward_kinematics, heading_orientation
from .skeleton import NUM_JOINTS, SMPL_JOINT_INDEX, SMPL_JOINT_NAMES, SMPL_PARENTS, template_offsets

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


def body_spheres(joints: np.ndarray, height_m, girth=1.0, shape=None) -> tuple[np.ndarray, np.ndarray]:
    """Sphere-swept body volume: joints (P, 24, 3) metres -> centres (P, S, 3), radii (P, S) metres.

    Radii scale with ``height_m`` (P,), a build factor ``girth`` (P,) (1 = average) and, if
    given, per-sphere multipliers ``shape`` (P, S) (:func:`random_build`). The head joint sits
    at the skull's base; its sweep extends along the neck->head direction.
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
    radii = np.concatenate([radii, extra_r], 1)
    if shape is not None:
        radii = radii * np.asarray(shape, float)
    return np.concatenate([centres, extra_c], 1), radii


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


@dataclass(frozen=True)
class RosetteScanConfig:
    """A non-spinning solid-state LiDAR at the origin (Livox-like rosette of two Risley prisms,
    :func:`freecap_core.synthetic.solid_state.rosette_directions`): boresight +x, horizontal;
    circular field of view ``fov_deg`` (full angle, deg); prism rates ``w1_hz``, ``w2_hz``;
    ``points_per_s`` returns per second integrated over ``integration_s`` (s) from ``t0_s`` (s)
    into one frame (a static scene); range noise, dropout and range limit as :class:`ScanConfig`."""

    fov_deg: float = 70.4
    w1_hz: float = 97.31
    w2_hz: float = 61.87
    points_per_s: float = 100_000.0
    integration_s: float = 0.1
    t0_s: float = 0.0
    range_noise_m: float = 0.02
    dropout: float = 0.03
    max_range_m: float = 100.0

    @property
    def rays_az_el_rad(self) -> tuple[np.ndarray, np.ndarray]:
        """The frame's rays: azimuth, elevation (radians, (R,) each) -- the rosette scanner's own."""
        from .synthetic.solid_state import rosette_directions

        n = int(round(self.points_per_s * self.integration_s))
        return rosette_directions(self.t0_s, n, self.points_per_s, np.deg2rad(self.fov_deg),
                                  w1_hz=self.w1_hz, w2_hz=self.w2_hz)


def random_rosette_config(rng: np.random.Generator) -> RosetteScanConfig:
    """A rosette scanner with its parameters drawn at random (training data: the model should not
    learn one product's pattern): field of view 38-85 deg (Mid-40 .. Avia/Mid-70 class), first
    prism 50-160 Hz, the second at 0.45-0.9 of it (in a continuous ratio, so never repeating),
    40 000-240 000 points per second, 0.05-0.3 s integrated per frame, a random start in the
    pattern, range noise 5-30 mm, dropout 0-8 %."""
    w1 = float(rng.uniform(50.0, 160.0))
    return RosetteScanConfig(fov_deg=float(rng.uniform(38.0, 85.0)), w1_hz=w1,
                             w2_hz=w1 * float(rng.uniform(0.45, 0.9)),
                             points_per_s=float(rng.uniform(40_000.0, 240_000.0)),
                             integration_s=float(rng.uniform(0.05, 0.3)), t0_s=float(rng.uniform(0.0, 100.0)),
                             range_noise_m=float(rng.uniform(0.005, 0.03)), dropout=float(rng.uniform(0.0, 0.08)))


def _angular_window(cp: np.ndarray, rp: np.ndarray):
    """A person's spheres (centres (S, 3) m, radii (S,) m) seen from the origin: the first sphere's azimuth, each
    sphere's azimuth relative to it (wrapped), each one's elevation and angular radius (radians, (S,) each)."""
    rng_xy = np.maximum(np.hypot(cp[:, 0], cp[:, 1]), 1e-3)
    az = np.arctan2(cp[:, 1], cp[:, 0])
    half = np.arcsin(np.clip(rp / np.maximum(np.linalg.norm(cp, axis=1), 1e-3), 0, 1))
    rel = np.angle(np.exp(1j * (az - az[0])))
    return az[0], rel, np.arctan2(cp[:, 2], rng_xy), half


def _nearest_sphere_hit(d: np.ndarray, cp: np.ndarray, rp: np.ndarray) -> np.ndarray:
    """Range (R,) m of each unit ray ``d`` (R, 3) from the origin to its nearest hit on the spheres (centres (S, 3),
    radii (S,)) beyond 5 cm; inf where it hits none."""
    b = d @ cp.T  # (R, S): distance along each ray to each centre's foot point
    disc = b * b - (np.sum(cp**2, 1) - rp**2)[None, :]
    th = np.where(disc >= 0, b - np.sqrt(np.maximum(disc, 0)), np.inf)
    return np.where(th > 0.05, th, np.inf).min(axis=1)


def _points(az: np.ndarray, el: np.ndarray, t: np.ndarray, owners: np.ndarray, rng) -> tuple[np.ndarray, np.ndarray]:
    """The returns (ray azimuth, elevation rad, range m, owner) as ``points (M, 4)`` float32 x, y, z, intensity and
    ``labels (M,)`` int64 (the intensity drawn from ``rng``: people brighter than the ground)."""
    xyz = np.c_[np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)] * t[:, None]
    inten = np.where(owners >= 0, 40.0, 10.0) + rng.uniform(0, 20, len(t))
    return np.c_[xyz, inten].astype(np.float32), owners.astype(np.int64)


def _first_returns(ids, ts, owners, config, rng):
    """Each ray's nearest hit among the candidate hits (lists of arrays: ray ids, ranges m, owners -1 ground / person
    index), beyond-range hits and ``config.dropout`` of the rest dropped, range noise added: (ids, ranges m, owners)
    of the returns."""
    ids, ts, owners = np.concatenate(ids), np.concatenate(ts), np.concatenate(owners)
    order = np.lexsort((ts, ids))
    first = np.r_[True, ids[order][1:] != ids[order][:-1]]
    sel = order[first]
    ids, ts, owners = ids[sel], ts[sel], owners[sel]
    keep = (ts < config.max_range_m) & (rng.random(len(ids)) >= config.dropout)
    ids, ts, owners = ids[keep], ts[keep], owners[keep]
    return ids, ts + rng.normal(0.0, config.range_noise_m, len(ts)), owners


def _cast_ray_set(c, r, ray_az, ray_el, ground_z_m, config, rng):
    """:func:`scan_spheres` for an arbitrary set of rays (azimuth, elevation (R,) radians)."""
    ids, ts, owners, windows = [], [], [], []
    ce_all = np.cos(ray_el)
    for p in range(len(c)):
        az0, rel, el, half = _angular_window(c[p], r[p])
        daz = np.angle(np.exp(1j * (ray_az - az0)))
        sel = np.flatnonzero((daz >= (rel - half).min()) & (daz <= (rel + half).max())
                             & (ray_el >= (el - half).min()) & (ray_el <= (el + half).max()))
        windows.append(sel)
        if len(sel) == 0:
            continue
        d = np.c_[ce_all[sel] * np.cos(ray_az[sel]), ce_all[sel] * np.sin(ray_az[sel]), np.sin(ray_el[sel])]
        th = _nearest_sphere_hit(d, c[p], r[p])
        ok = np.isfinite(th)
        ids.append(sel[ok])
        ts.append(th[ok])
        owners.append(np.full(int(ok.sum()), p))
    if ground_z_m is not None and windows:
        g = np.unique(np.concatenate(windows))
        g = g[ray_el[g] < -1e-6]
        ids.append(g)
        ts.append(ground_z_m / np.sin(ray_el[g]))
        owners.append(np.full(len(g), -1))
    if not ids or sum(len(i) for i in ids) == 0:  # no ray in any window: nothing seen
        return np.zeros((0, 4), np.float32), np.zeros(0, np.int64)
    ids, t, owners = _first_returns(ids, ts, owners, config, rng)
    return _points(ray_az[ids], ray_el[ids], t, owners, rng)


def scan_spheres(centres: np.ndarray, radii: np.ndarray, *, ground_z_m: float | None,
                 config: ScanConfig | RosetteScanConfig, rng: np.random.Generator,
                 full_ground: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast people (spheres ``centres`` (P, S, 3), ``radii`` (P, S)) and the ground plane.

    ``config`` a :class:`ScanConfig` (spinning multi-beam) or a :class:`RosetteScanConfig`
    (solid-state rosette: its frame's rays; the ground is traced with the rays of the people's
    windows, ``full_ground`` does not apply).

    Each person is traced only with the rays inside its angular window (azimuth and
    elevation); the ground (``z = ground_z_m``, None for none) with every ray of the people's
    columns, or every ray of the sweep with ``full_ground``. Returns ``points (M, 4)`` float32
    x, y, z, intensity and ``labels (M,)`` int64: person index or -1 (ground). The nearest hit
    of each ray wins, so people occlude each other.
    """
    c = np.asarray(centres, float)
    r = np.asarray(radii, float)
    if isinstance(config, RosetteScanConfig):
        ray_az, ray_el = config.rays_az_el_rad
        return _cast_ray_set(c, r, ray_az, ray_el, ground_z_m, config, rng)
    elev = config.elevations_rad
    B = len(elev)
    res = np.deg2rad(config.azimuth_res_deg)
    ncol = int(round(2 * np.pi / res))
    ids, ts, owners = [], [], []
    person_cols = []
    for p in range(len(c)):  # a few people per scene; everything inside is vectorised
        az0, rel, el, half = _angular_window(c[p], r[p])
        col = np.arange(int(np.floor((az0 + (rel - half).min()) / res)),
                        int(np.ceil((az0 + (rel + half).max()) / res)) + 1) % ncol
        beams = np.flatnonzero((elev >= (el - half).min()) & (elev <= (el + half).max()))
        person_cols.append(col)
        if len(beams) == 0 or len(col) == 0:
            continue
        azc = col * res
        ce, se = np.cos(elev[beams]), np.sin(elev[beams])
        d = np.stack([ce[None, :] * np.cos(azc)[:, None], ce[None, :] * np.sin(azc)[:, None],
                      np.broadcast_to(se[None, :], (len(col), len(beams)))], -1).reshape(-1, 3)
        th = _nearest_sphere_hit(d, c[p], r[p])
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
    ids, t, owners = _first_returns(ids, ts, owners, config, rng)
    return _points((ids // B) * res, elev[ids % B], t, owners, rng)


#: Pose kinds of :func:`random_body_pose` and the default mix (weights sum to 1).
POSE_KINDS = ("walk", "run", "stand", "gesture", "crouch", "step", "random")
POSE_KIND_WEIGHTS = (0.17, 0.12, 0.10, 0.22, 0.14, 0.10, 0.15)
_ARM_JOINTS = ("left_shoulder", "right_shoulder", "left_elbow", "right_elbow")


def _mirror_rotvec(rv: np.ndarray) -> np.ndarray:
    """Left/right mirror of local rotations (..., 3) in the template (mirror plane x = 0)."""
    return rv * np.array([1.0, -1.0, -1.0])


def random_arms(rng: np.random.Generator, n: int, *, symmetric_p: float = 0.3) -> np.ndarray:
    """``n`` random arm poses: (n, 4, 3) local axis-angle (radians) for left shoulder, right
    shoulder, left elbow, right elbow (template axes, see :func:`random_body_pose`).

    The upper arm points anywhere in the shoulder's reachable cone: elevation 3-172 deg from
    hanging straight down, horizontal direction from 29 deg behind the lateral axis to 42 deg
    across the front; then a twist about the upper arm (-97..57 deg: forearm up .. down when
    the elbow bends) and an elbow flexion of 0-138 deg. With probability ``symmetric_p`` both
    arms mirror each other (raised both hands, T-poses, arms forward), else they are drawn
    independently.
    """
    from scipy.spatial.transform import Rotation

    def one_side(m):
        phi = rng.uniform(0.05, 3.0, m)  # elevation from straight down
        psi = rng.uniform(-0.5, 2.3, m)  # 0 lateral (+x), pi/2 forward (+z)
        d = np.c_[np.sin(phi) * np.cos(psi), -np.cos(phi), np.sin(phi) * np.sin(psi)]
        axis = np.c_[np.zeros(m), -d[:, 2], d[:, 1]]  # (1, 0, 0) x d
        s = np.linalg.norm(axis, axis=1)
        ang = np.arccos(np.clip(d[:, 0], -1.0, 1.0))
        rv_min = axis / np.maximum(s, 1e-9)[:, None] * ang[:, None]
        tw = rng.uniform(-1.7, 1.0, m)
        sh = (Rotation.from_rotvec(d * tw[:, None]) * Rotation.from_rotvec(rv_min)).as_rotvec()
        flex = np.where(rng.random(m) < 0.3, rng.uniform(0.0, 0.3, m), rng.uniform(0.0, 2.4, m))
        el = np.c_[np.zeros(m), -flex, np.zeros(m)]
        return sh, el

    sh_l, el_l = one_side(n)
    sh_r, el_r = one_side(n)
    sym = rng.random(n) < symmetric_p
    sh_r[sym], el_r[sym] = sh_l[sym], el_l[sym]
    return np.stack([sh_l, _mirror_rotvec(sh_r), el_l, _mirror_rotvec(el_r)], axis=1)


def random_body_pose(rng: np.random.Generator, n: int, *, kinds=POSE_KINDS, weights=None, arm_mix: float = 0.0):
    """``n`` random body poses (n, 24, 3) axis-angle (radians), global orientation zero (y-up template).

    Kinds (``kinds``, drawn with ``weights``; default :data:`POSE_KIND_WEIGHTS` for the default
    kinds, else uniform): ``walk`` (gait at a random phase), ``run`` (longer strides, bent
    elbows, forward lean), ``stand`` (upright, arms down, weight shifts), ``gesture`` (standing
    with :func:`random_arms`), ``crouch`` (squats/bends, arms down or anywhere), ``step`` (one
    leg lifted or stepping out, dance-like), ``random`` (joint angles inside anatomical ranges).
    ``arm_mix``: probability that a walk/stand/crouch/step pose gets :func:`random_arms`
    instead of its own arms (legs and arms drawn independently). SMPL template axes: +y up,
    facing +z, left at +x (hip flexion forward = negative x rotation, knee flexion positive x,
    left shoulder raising positive z, swinging forward negative y, left elbow flexion negative
    y; mirrored on the right).
    """
    th = np.zeros((n, NUM_JOINTS, 3))
    kinds = tuple(kinds)
    if weights is None:
        weights = POSE_KIND_WEIGHTS if kinds == POSE_KINDS else np.full(len(kinds), 1.0 / len(kinds))
    w = np.asarray(weights, float)
    kind = rng.choice(len(kinds), n, p=w / w.sum())
    J = SMPL_JOINT_INDEX
    u = lambda lo, hi, m=n: rng.uniform(lo, hi, m)  # noqa: E731
    # arms down to the side by default (T-pose is rare in real life)
    th[:, J["left_shoulder"], 2] = u(-1.45, -0.9)
    th[:, J["right_shoulder"], 2] = u(0.9, 1.45)
    th[:, J["left_elbow"], 1] = u(-0.5, 0.0)
    th[:, J["right_elbow"], 1] = u(0.0, 0.5)
    arm_idx = [J[a] for a in _ARM_JOINTS]
    for ki, name in enumerate(kinds):
        m = np.flatnonzero(kind == ki)
        k = len(m)
        if k == 0:
            continue
        if name in ("walk", "run"):
            run = name == "run"
            ph = rng.uniform(0, 2 * np.pi, k)
            amp = rng.uniform(0.45, 0.85, k) if run else rng.uniform(0.25, 0.55, k)
            s = np.sin(ph)
            flex0 = -rng.uniform(0.1, 0.35, k) if run else 0.0  # hips flexed on average when running
            th[m, J["left_hip"], 0] = -amp * s + flex0
            th[m, J["right_hip"], 0] = amp * s + flex0
            kg = 1.9 if run else 1.4
            k0 = rng.uniform(0.2, 0.45, k) if run else 0.05
            th[m, J["left_knee"], 0] = amp * kg * np.maximum(0, np.sin(ph + 1.2)) + k0
            th[m, J["right_knee"], 0] = amp * kg * np.maximum(0, np.sin(ph + 1.2 + np.pi)) + k0
            arm = (1.0 if run else 0.6) * amp * s
            th[m, J["left_shoulder"], 1] = arm
            th[m, J["right_shoulder"], 1] = -arm
            lo, hi = (1.0, 1.9) if run else (0.1, 0.8)
            th[m, J["left_elbow"], 1] = -rng.uniform(lo, hi, k)
            th[m, J["right_elbow"], 1] = rng.uniform(lo, hi, k)
            th[m, J["spine1"], 0] = rng.uniform(0.05, 0.35, k) if run else rng.uniform(0.0, 0.15, k)
        elif name == "stand":
            th[m, J["left_hip"]] = np.c_[u(-0.15, 0.1, k), u(-0.2, 0.2, k), u(-0.05, 0.2, k)]
            th[m, J["right_hip"]] = np.c_[u(-0.15, 0.1, k), u(-0.2, 0.2, k), u(-0.2, 0.05, k)]
            th[m, J["left_knee"], 0] = u(0.0, 0.25, k)
            th[m, J["right_knee"], 0] = u(0.0, 0.25, k)
        elif name == "gesture":
            th[m[:, None], arm_idx] = random_arms(rng, k)
            th[m, J["left_hip"], 2] = u(-0.05, 0.35, k)
            th[m, J["right_hip"], 2] = u(-0.35, 0.05, k)
            th[m, J["left_knee"], 0] = u(0.0, 0.3, k)
            th[m, J["right_knee"], 0] = u(0.0, 0.3, k)
            th[m, J["spine2"]] = np.c_[u(-0.1, 0.2, k), u(-0.3, 0.3, k), u(-0.15, 0.15, k)]
        elif name == "crouch":
            f = rng.uniform(0.2, 1.0, k)
            th[m, J["left_hip"], 0] = -1.8 * f + u(-0.2, 0.2, k)
            th[m, J["right_hip"], 0] = -1.8 * f + u(-0.2, 0.2, k)
            th[m, J["left_hip"], 2] = u(-0.05, 0.4, k)
            th[m, J["right_hip"], 2] = u(-0.4, 0.05, k)
            th[m, J["left_knee"], 0] = 2.2 * f * u(0.4, 1.0, k)
            th[m, J["right_knee"], 0] = 2.2 * f * u(0.4, 1.0, k)
            th[m, J["spine1"], 0] = u(0.0, 0.6, k)
            th[m, J["spine2"], 0] = u(0.0, 0.3, k)
        elif name == "step":
            lift = rng.random(k) < 0.5  # which leg moves
            hip = np.c_[u(-1.3, 0.4, k), u(-0.4, 0.4, k), u(-0.1, 0.6, k)]
            knee = u(0.0, 1.8, k)
            other = np.c_[u(-0.2, 0.15, k), u(-0.2, 0.2, k), u(-0.05, 0.25, k)]
            lh = np.where(lift[:, None], hip, other)
            rh = _mirror_rotvec(np.where(lift[:, None], other, hip))
            th[m, J["left_hip"]] = lh
            th[m, J["right_hip"]] = rh
            th[m, J["left_knee"], 0] = np.where(lift, knee, u(0.0, 0.4, k))
            th[m, J["right_knee"], 0] = np.where(lift, u(0.0, 0.4, k), knee)
            th[m, J["spine2"]] = np.c_[u(-0.15, 0.2, k), u(-0.35, 0.35, k), u(-0.2, 0.2, k)]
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
        else:
            raise ShapeError(f"random_body_pose: unknown pose kind {name!r}; use some of {POSE_KINDS}")
        if arm_mix > 0 and name in ("walk", "stand", "crouch", "step"):
            mm = m[rng.random(k) < arm_mix]
            if len(mm):
                th[mm[:, None], arm_idx] = random_arms(rng, len(mm))
    # small variation everywhere (spine twist, ankles, wrists, head)
    for jn, s in (("spine3", 0.08), ("head", 0.15), ("left_ankle", 0.15), ("right_ankle", 0.15),
                  ("left_wrist", 0.3), ("right_wrist", 0.3), ("left_collar", 0.08), ("right_collar", 0.08)):
        th[:, J[jn]] += rng.normal(0, s, (n, 3))
    return th


#: Bone groups of :func:`random_bone_scale` (bone b ends at joint b + 1).
_BONE_GROUPS = {
    "legs": ("left_knee", "right_knee", "left_ankle", "right_ankle"),
    "hips": ("left_hip", "right_hip"),
    "spine": ("spine1", "spine2", "spine3", "neck"),
    "shoulders": ("left_collar", "right_collar"),
    "arms": ("left_elbow", "right_elbow", "left_wrist", "right_wrist"),
}


def random_bone_scale(rng: np.random.Generator, n: int, sd: float = 0.06) -> np.ndarray:
    """Per-person bone-length multipliers (n, 23) for :func:`posed_people` (body proportions):
    one log-normal factor per group (legs, hip width, spine, shoulder width, arms; sd ``sd``,
    1.6x for the widths), left and right alike."""
    out = np.ones((n, NUM_JOINTS - 1))
    for g, names in _BONE_GROUPS.items():
        f = np.exp(rng.normal(0.0, sd * (1.6 if g in ("hips", "shoulders") else 1.0), n))
        out[:, [SMPL_JOINT_INDEX[j] - 1 for j in names]] = f[:, None]
    return out


def random_build(rng: np.random.Generator, n: int, sd: float = 0.1) -> np.ndarray:
    """Per-person, per-sphere radius multipliers (n, S) for :func:`body_spheres` (body shape):
    log-normal factors per body part (torso, arms, legs, head; sd ``sd``) times 4 % per sphere."""
    parts = np.array([_sphere_part(c) for c in _SPH_CHILD] + [0] * 6)
    f = np.exp(rng.normal(0.0, sd, (n, 4)))[:, parts]
    return f * np.exp(rng.normal(0.0, 0.04, f.shape))


def _sphere_part(child: int) -> int:
    name = SMPL_JOINT_NAMES[child]
    if name in ("head", "neck"):
        return 3
    if any(k in name for k in ("shoulder", "elbow", "wrist", "hand")):
        return 1
    if any(k in name for k in ("knee", "ankle", "foot")):
        return 2
    return 0


def posed_people(rng: np.random.Generator, n: int, *, ground_z_m: float, positions_xy: np.ndarray,
                 heights_m: np.ndarray | None = None, yaw_rad: np.ndarray | None = None, kinds=None,
                 arm_mix: float = 0.0, bone_scale: np.ndarray | None = None):
    """``n`` people standing on the ground at ``positions_xy`` (n, 2): returns joints (n, 24, 3)
    world metres, theta (n, 24, 3) (θ[0] the world orientation), heights (n,).

    ``kinds``/``arm_mix``: see :func:`random_body_pose`; ``bone_scale`` (n, 23) body
    proportions (:func:`random_bone_scale`), None for the template's. The pelvis height is set
    so the lowest foot/ankle joint clears the ground by the foot's radius (people stand on the
    ground, also when crouching).
    """
    heights = rng.uniform(1.5, 1.95, n) if heights_m is None else np.asarray(heights_m, float)
    yaw = rng.uniform(-np.pi, np.pi, n) if yaw_rad is None else np.asarray(yaw_rad, float)
    theta = random_body_pose(rng, n, **({} if kinds is None else {"kinds": kinds}), arm_mix=arm_mix)
    theta[:, 0] = heading_orientation(yaw)
    # a little whole-body lean
    lean = rotvec_to_matrix_scipy(np.c_[rng.normal(0, 0.04, (n, 2)), np.zeros(n)])
    from scipy.spatial.transform import Rotation

    theta[:, 0] = Rotation.from_matrix(lean @ rotvec_to_matrix_scipy(theta[:, 0])).as_rotvec()
    off = template_offsets(heights, bone_scale)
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


__all__ = ["ScanConfig", "RosetteScanConfig", "random_rosette_config", "BEAM_VFOV_DEG", "body_spheres", "scan_spheres", "random_body_pose", "random_arms",
           "random_bone_scale", "random_build", "posed_people", "person_points", "POSE_KINDS", "POSE_KIND_WEIGHTS"]
