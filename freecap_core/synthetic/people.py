"""Synthetic people: bodies (height, build), layout, paths on the ground and their posed skeletons.

A :class:`Crowd` is drawn once from a :class:`~freecap_core.synthetic.config.SceneConfig` and a
seed; :meth:`Crowd.evaluate` then gives the exact pose of everyone at any LiDAR-clock time,
vectorised over times x people. Paths are integrated on a dense time grid (25 Hz) with a simple
steering model (wander along curved paths, stay inside the area, steer and slow to avoid
others) and linearly interpolated at query times.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ShapeError
from ..geometry import matrix_to_rotvec_shepperd
from ..kinematics import TEMPLATE_TO_ZUP, forward_kinematics_from_matrices
from ..skeleton import NUM_BONES, SMPL_JOINT_INDEX, SMPL_MIRROR, template_offsets
from ._rot import euler_zyx_to_matrix, rot_z
from .config import MOVING_MOTIONS, PersonSpec, SceneConfig
from .motions import MotionParams, motion_euler

J = SMPL_JOINT_INDEX
GRID_DT_S = 0.04

#: Body capsules (joint a, joint b, radius as a fraction of body height). Joint index 24 is a
#: virtual head-top point (head + 0.6 * (head - neck)). Used by the LiDAR ray-caster and by the
#: occlusion tests of both detector stand-ins.
CAPSULES = np.array(
    [
        (1, 16, 0.055), (2, 17, 0.055), (0, 12, 0.07),    # torso (two sides + core)
        (15, 24, 0.058),                                  # head
        (16, 18, 0.026), (17, 19, 0.026), (18, 20, 0.021), (19, 21, 0.021),  # arms
        (20, 22, 0.018), (21, 23, 0.018),                 # hands
        (1, 4, 0.047), (2, 5, 0.047), (4, 7, 0.031), (5, 8, 0.031),  # legs
        (7, 10, 0.024), (8, 11, 0.024),                   # feet
    ]
)
CAPSULE_A = CAPSULES[:, 0].astype(np.int64)
CAPSULE_B = CAPSULES[:, 1].astype(np.int64)
CAPSULE_R_PER_H = CAPSULES[:, 2]
NUM_CAPSULES = len(CAPSULES)


def capsule_endpoints(joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Capsule axis endpoints from joints (..., 24, 3) -> (a (..., S, 3), b (..., S, 3)) metres."""
    head_top = joints[..., J["head"], :] + 0.6 * (joints[..., J["head"], :] - joints[..., J["neck"], :])
    ext = np.concatenate([joints, head_top[..., None, :]], axis=-2)
    return ext[..., CAPSULE_A, :], ext[..., CAPSULE_B, :]


#: Forward kinematics from local rotation matrices (the simulator builds poses as matrices).
fk_matrices = forward_kinematics_from_matrices


@dataclass(frozen=True)
class PoseBatch:
    """Everyone's exact pose at T query times (LiDAR clock).

    theta (T, P, 24, 3) axis-angle (theta[..., 0, :] global orientation); trans (T, P, 3) pelvis
    world metres; joints (T, P, 24, 3) world metres; head_rot (T, P, 3, 3) global rotation of
    the head (for COCO face points).
    """

    t: np.ndarray
    theta: np.ndarray
    trans: np.ndarray
    joints: np.ndarray
    head_rot: np.ndarray


class Crowd:
    """The people of one scene, drawn from ``config`` with ``rng``; poses at any time via :meth:`evaluate`."""

    def __init__(self, config: SceneConfig, rng: np.random.Generator, seconds: float):
        self.config = config
        specs = list(config.people)
        mix_m = [m for m, _ in config.motion_mix]
        mix_w = np.array([w for _, w in config.motion_mix], float)
        for _ in range(int(config.num_people)):
            specs.append(PersonSpec(motion=str(rng.choice(mix_m, p=mix_w / mix_w.sum()))))
        if config.synchronised:
            m0 = specs[0].motion
            specs = [PersonSpec(m0, s.height_m, s.start_xy_m, specs[0].speed_mps, specs[0].phase, s.enter_s, s.leave_s)
                     for s in specs]
        self.specs = tuple(specs)
        P = len(specs)
        self.num_people = P
        self.person_ids = np.arange(1, P + 1, dtype=np.int64)
        self.motions = tuple(s.motion for s in specs)
        # --- bodies
        h = rng.normal(1.72, 0.10, P).clip(1.5, 1.95)
        self.heights_m = np.array([s.height_m if s.height_m is not None else hh for s, hh in zip(specs, h)])
        bs = rng.normal(1.0, 0.035, (P, NUM_BONES))
        leg = rng.normal(1.0, 0.025, (P, 1))  # long/short legs
        arm = rng.normal(1.0, 0.025, (P, 1))
        legs = np.array([J[n] - 1 for n in ("left_knee", "right_knee", "left_ankle", "right_ankle")])
        arms = np.array([J[n] - 1 for n in ("left_elbow", "right_elbow", "left_wrist", "right_wrist")])
        bs[:, legs] *= leg
        bs[:, arms] *= arm
        mirror_bone = SMPL_MIRROR[1:] - 1
        self.bone_scale = 0.5 * (bs + bs[:, mirror_bone])  # left/right symmetric builds
        self.offsets = template_offsets(self.heights_m, self.bone_scale)  # (P, 24, 3)
        self.girth = rng.normal(1.0, 0.08, P).clip(0.8, 1.25)
        #: (P, S) capsule radii, metres
        self.capsule_radii = CAPSULE_R_PER_H[None, :] * (self.heights_m * self.girth)[:, None]
        # --- motion parameters
        sync = config.synchronised
        shared = MotionParams(float(rng.uniform(0.9, 1.1)), float(rng.uniform(0.9, 1.1)), float(rng.uniform()),
                              bool(rng.uniform() < 0.3))
        params = []
        for s in specs:
            if sync:
                mp = shared
            else:
                mp = MotionParams(float(rng.uniform(0.85, 1.15)), float(rng.uniform(0.85, 1.15)),
                                  float(rng.uniform()) if s.phase is None else float(s.phase),
                                  bool(rng.uniform() < 0.3),
                                  1.3 if s.motion == "run" else float(rng.uniform(0.75, 0.85)))
            if s.motion == "run":
                mp = MotionParams(mp.amplitude, mp.tempo, mp.phase, mp.both_hands, 1.3)
            params.append(mp)
        self.params = tuple(params)
        speeds = np.array([
            s.speed_mps if s.speed_mps is not None
            else (rng.uniform(2.4, 3.4) if s.motion == "run" else rng.uniform(1.0, 1.5) if s.motion in ("walk", "wander")
                  else 0.0)
            for s in specs
        ])
        self.speeds = speeds
        self.moving = np.array([s.motion in MOVING_MOTIONS for s in specs])
        # --- layout and paths
        start = self._layout(rng)
        self._simulate_paths(rng, start, seconds)

    # ------------------------------------------------------------------ layout
    def _layout(self, rng) -> np.ndarray:
        cfg = self.config
        P = self.num_people
        c = np.asarray(cfg.area_center_m, float)
        half = 0.5 * np.asarray(cfg.area_size_m, float)
        pts = np.zeros((P, 2))
        fixed = [s.start_xy_m is not None for s in self.specs]
        spacing = cfg.min_spacing_m
        for i, s in enumerate(self.specs):
            if fixed[i]:
                pts[i] = s.start_xy_m
                continue
            for attempt in range(4000):
                q = c + rng.uniform(-half, half)
                sp = spacing * (0.8 if attempt > 2000 else 1.0)
                if np.linalg.norm(q) < cfg.min_range_m:
                    continue
                if i and np.min(np.linalg.norm(pts[:i] - q, axis=1)) < sp:
                    continue
                break
            else:
                raise ShapeError(f"scene {cfg.name}: cannot place {P} people {spacing} m apart in a "
                                 f"{cfg.area_size_m} m area; enlarge area_size_m or lower min_spacing_m")
            pts[i] = q
        return pts

    def _simulate_paths(self, rng, start, seconds):
        """Integrate everyone's ground path on a dense grid covering [-1, seconds + 1] s."""
        cfg = self.config
        P = self.num_people
        tg = np.arange(-1.0, seconds + 1.0 + GRID_DT_S, GRID_DT_S)
        G = len(tg)
        c = np.asarray(cfg.area_center_m, float)
        half = 0.5 * np.asarray(cfg.area_size_m, float)
        inner = np.maximum(half - 1.0, 0.5)
        # wander: heading rate = sum of two slow sinusoids (rad/s) -> curved paths, radius ~ 3-8 m
        amp = rng.uniform(0.15, 0.35, (P, 2))
        freq = rng.uniform(0.03, 0.12, (P, 2))
        phs = rng.uniform(0, 2 * np.pi, (P, 2))
        heading = np.arctan2(c[1] - start[:, 1], c[0] - start[:, 0]) + rng.uniform(-1.2, 1.2, P)
        base_yaw_static = rng.uniform(-np.pi, np.pi, P)
        if cfg.synchronised:  # a dance class: everyone faces the same way (towards the LiDAR side)
            base_yaw_static[:] = np.arctan2(-c[1], -c[0]) + np.pi / 2 + rng.uniform(-0.3, 0.3)
        pos = start.copy()
        xy = np.empty((G, P, 2))
        hd = np.empty((G, P))
        spd = np.empty((G, P))
        mv = self.moving
        for g in range(G):
            t = tg[g]
            xy[g] = pos
            hd[g] = heading
            if not mv.any():
                spd[g] = 0.0
                continue
            rate = (amp * np.sin(2 * np.pi * freq * t + phs)).sum(axis=1)
            # stay inside the area: steer towards the centre when outside the inner rectangle
            out = np.abs(pos - c) > inner
            to_c = np.arctan2(c[1] - pos[:, 1], c[0] - pos[:, 0])
            d_c = np.angle(np.exp(1j * (to_c - heading)))
            rate = np.where(out.any(axis=1), 1.2 * d_c, rate)
            rng_xy = np.linalg.norm(pos, axis=1)
            away = np.arctan2(pos[:, 1], pos[:, 0])
            d_a = np.angle(np.exp(1j * (away - heading)))
            rate = np.where(rng_xy < cfg.min_range_m + 0.5, 1.5 * d_a, rate)
            # avoid others: neighbours within 2.5 m ahead make the walker turn away and slow down
            d = pos[None, :, :] - pos[:, None, :]  # (P, P, 2) from i to j
            dist = np.linalg.norm(d, axis=-1) + np.eye(P) * 1e9
            fwd = np.stack([np.cos(heading), np.sin(heading)], -1)
            ahead = np.einsum("ijk,ik->ij", d, fwd)
            side = fwd[:, 0, None] * d[..., 1] - fwd[:, 1, None] * d[..., 0]  # >0: j to the left of i
            threat = (dist < 2.5) & (ahead > -0.2)
            push = np.where(threat, -np.sign(side + 1e-9) * (2.5 - dist) / 2.5, 0.0).sum(axis=1)
            rate = rate + 2.0 * push
            closest = np.where(ahead > 0, dist, 1e9).min(axis=1)
            slow = np.clip((closest - 0.7) / 1.3, 0.15, 1.0)
            v = self.speeds * slow * mv
            spd[g] = v
            heading = heading + np.where(mv, rate, 0.0) * GRID_DT_S
            pos = pos + (v * GRID_DT_S)[:, None] * np.stack([np.cos(heading), np.sin(heading)], -1)
            # hard separation: movers are pushed out of anyone closer than 0.55 m
            d = pos[:, None, :] - pos[None, :, :]
            dist = np.linalg.norm(d, axis=-1) + np.eye(P) * 1e9
            overlap = np.clip(0.55 - dist, 0.0, None)
            corr = (d / dist[..., None] * overlap[..., None]).sum(axis=1)
            pos = pos + np.where(mv[:, None], corr, 0.0)
        self.grid_t = tg
        self.grid_xy = xy
        # yaw of the template: forward (cos h, sin h) = (sin yaw, -cos yaw)  ->  yaw = h + pi/2
        yaw = np.where(mv[None, :], hd + np.pi / 2, base_yaw_static[None, :])
        self.grid_yaw = np.unwrap(yaw, axis=0)
        step = np.zeros((G, P))
        step[1:] = np.linalg.norm(np.diff(xy, axis=0), axis=-1)
        self.grid_dist = np.cumsum(step, axis=0)

    # ------------------------------------------------------------------ evaluation
    def _interp(self, t: np.ndarray, arr: np.ndarray) -> np.ndarray:
        """Linear interpolation of grid values (G, P, ...) at times t (T,) -> (T, P, ...)."""
        tg = self.grid_t
        idx = np.clip(np.searchsorted(tg, t) - 1, 0, len(tg) - 2)
        w = np.clip((t - tg[idx]) / GRID_DT_S, 0.0, 1.0)
        w = w.reshape((-1,) + (1,) * (arr.ndim - 1))
        return arr[idx] * (1 - w) + arr[idx + 1] * w

    def present(self, t) -> np.ndarray:
        """(T, P) bool: who is in the scene at LiDAR-clock times t (PersonSpec.enter_s / leave_s)."""
        t = np.atleast_1d(np.asarray(t, float))[:, None]
        enter = np.array([-np.inf if s.enter_s is None else s.enter_s for s in self.specs])
        leave = np.array([np.inf if s.leave_s is None else s.leave_s for s in self.specs])
        return (t >= enter[None]) & (t < leave[None])

    def ground_xy(self, t) -> np.ndarray:
        """Pelvis ground position (T, P, 2) world metres at LiDAR-clock times t (T,)."""
        return self._interp(np.atleast_1d(np.asarray(t, float)), self.grid_xy)

    def evaluate_chunked(self, t, *, chunk: int = 256, need_theta: bool = True) -> PoseBatch:
        """:meth:`evaluate` over many times in chunks (bounded temporaries for long scenes)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if len(t) <= chunk:
            return self.evaluate(t, need_theta=need_theta)
        parts = [self.evaluate(t[i:i + chunk], need_theta=need_theta) for i in range(0, len(t), chunk)]
        cat = lambda k: None if getattr(parts[0], k) is None else np.concatenate([getattr(p, k) for p in parts])  # noqa: E731
        return PoseBatch(t, cat("theta"), cat("trans"), cat("joints"), cat("head_rot"))

    def evaluate(self, t, *, need_theta: bool = True) -> PoseBatch:
        """Everyone's exact pose at LiDAR-clock times ``t`` (T,) seconds -> :class:`PoseBatch`.

        With ``need_theta=False`` the axis-angle pose is skipped (``theta`` is None): faster.
        People absent at a time (:meth:`present`) get NaN joints, theta, trans and head rotation.
        """
        t = np.atleast_1d(np.asarray(t, dtype=float))
        T, P = len(t), self.num_people
        xy = self._interp(t, self.grid_xy)
        yaw = self._interp(t, self.grid_yaw)
        dist = self._interp(t, self.grid_dist)
        E = np.empty((T, P, 24, 3))
        pelvis = np.empty((T, P, 3))
        lift = np.empty((T, P))
        dyaw = np.empty((T, P))
        for i in range(P):  # per person (motions differ), vectorised over time
            prm = self.params[i]
            gait = None
            if self.moving[i]:
                gait = 2 * np.pi * (dist[:, i] / (prm.stride_per_height * self.heights_m[i]) + prm.phase)
            E[:, i], pelvis[:, i], lift[:, i], dyaw[:, i] = motion_euler(self.motions[i], t, gait, prm)
        local = euler_zyx_to_matrix(E)  # (T, P, 24, 3, 3)
        local[:, :, 0] = rot_z(yaw + dyaw) @ TEMPLATE_TO_ZUP @ euler_zyx_to_matrix(pelvis)
        theta = matrix_to_rotvec_shepperd(local) if need_theta else None
        root = np.concatenate([xy, np.zeros((T, P, 1))], axis=-1)
        joints, glob = fk_matrices(local, root, self.offsets[None])
        # keep the lowest sole point on the ground: ankle joint 0.039 H and toe joint 0.012 H above it
        H = self.heights_m[None, :]
        sole = np.minimum(
            np.minimum(joints[..., J["left_ankle"], 2], joints[..., J["right_ankle"], 2]) - 0.039 * H,
            np.minimum(joints[..., J["left_foot"], 2], joints[..., J["right_foot"], 2]) - 0.012 * H,
        )
        dz = self.config.ground_z_m - sole + lift
        joints[..., 2] += dz[..., None]
        root[..., 2] = dz
        head = glob[:, :, J["head"]]
        absent = ~self.present(t)
        if absent.any():
            joints[absent] = np.nan
            root[absent] = np.nan
            head[absent] = np.nan
            if theta is not None:
                theta[absent] = np.nan
        return PoseBatch(t, theta, root, joints, head)
