"""Structured human motions as local joint rotations of the SMPL-24 skeleton.

Each motion is a function of time (and, for walking/running, of the distance travelled) that
returns per-joint local rotations in the template's rest frame (+y up, +z forward, +x the
subject's left; see ``docs/conventions.md``). Angles are set as extrinsic z-y-x Euler angles
per joint, ``R_j = Rx(x) Ry(y) Rz(z)``, so for a hanging limb ``Rz`` first brings the arm
down from the T-pose and ``Rx`` then swings it. Sign conventions used below (checked in
``tests/core/synthetic/test_synthetic_people.py``):

- hip flexion (thigh forward): x < 0; knee flexion (shin back): x > 0; ankle dorsiflexion: x < 0
- spine/neck bending forward: x > 0; arm down from the T-pose: left shoulder z < 0, right z > 0
- arm swing forward (arm hanging): x < 0; elbow flexion: left y < 0, right y > 0
- hip abduction (leg out): left z > 0, right z < 0

The gait models follow the textbook sagittal-plane joint angle curves of walking (hip ~ +-20 deg,
knee up to ~60 deg in swing, arm swing opposite to the leg) and running (hip ~ +-35 deg, knee up to
~95 deg, elbows ~85 deg); the pelvis bob comes from keeping the lowest foot on the ground
(:func:`freecap_core.synthetic.people.ground_roots`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ..skeleton import NUM_JOINTS, SMPL_JOINT_INDEX

J = SMPL_JOINT_INDEX
_DEG = np.pi / 180.0


@dataclass(frozen=True)
class MotionParams:
    """Per-person variation of a motion: amplitude and tempo scale, phase in [0, 1), style flags."""

    amplitude: float = 1.0
    tempo: float = 1.0
    phase: float = 0.0
    both_hands: bool = False
    stride_per_height: float = 0.8


def _smooth_bump(u, a, b):
    """0 outside [a, b], a raised-cosine bump peaking at the middle of [a, b]."""
    s = np.clip((u - a) / (b - a), 0.0, 1.0)
    return 0.5 * (1.0 - np.cos(2.0 * np.pi * s))


def _smoothstep(u, a, b):
    s = np.clip((u - a) / (b - a), 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def _arms_down(E, amp=1.0, abduct_deg=8.0):
    """Relaxed arms hanging ~``abduct_deg`` from the body, elbows slightly bent."""
    E[:, J["left_shoulder"], 0] = -(90.0 - abduct_deg)
    E[:, J["right_shoulder"], 0] = 90.0 - abduct_deg
    E[:, J["left_elbow"], 1] = -10.0 * amp
    E[:, J["right_elbow"], 1] = 10.0 * amp


def _gait(E, phi, *, hip_amp, hip_mean, knee_swing, knee_stance, arm_amp, elbow_mean, elbow_amp, lean, twist):
    """Fill a walking/running gait. ``phi`` (T,) radians: 0..2pi per stride (left heel strike at pi/2)."""
    for side, ph in (("left", phi), ("right", phi + np.pi)):
        s, c = np.sin(ph), np.cos(ph)
        E[:, J[f"{side}_hip"], 2] = -(hip_mean + hip_amp * s)
        E[:, J[f"{side}_knee"], 2] = 4.0 + knee_swing * np.maximum(0.0, c) ** 1.5 + knee_stance * np.maximum(0.0, -c) ** 4
        E[:, J[f"{side}_ankle"], 2] = -8.0 * np.sin(ph + 0.6)
    _arms_down(E)
    for side, sign, ph in (("left", -1.0, phi + np.pi), ("right", 1.0, phi)):
        s = np.sin(ph)
        E[:, J[f"{side}_shoulder"], 2] = -arm_amp * s
        E[:, J[f"{side}_elbow"], 1] = sign * (elbow_mean + elbow_amp * (0.5 + 0.5 * s))
    E[:, J["spine1"], 2] = lean * 0.5
    E[:, J["spine2"], 2] = lean * 0.3
    E[:, J["spine3"], 1] = -twist * np.sin(phi)  # thorax counter-rotation
    E[:, J["neck"], 1] = twist * 0.5 * np.sin(phi)
    pelvis = np.stack([2.0 * np.sin(2 * phi), twist * np.sin(phi), np.full_like(phi, lean * 0.4)], axis=-1)
    return pelvis


def motion_euler(motion: str, t: np.ndarray, gait_phase: np.ndarray | None, p: MotionParams):
    """Euler angles of one person's motion over times ``t`` (T,) seconds.

    Returns ``(euler_deg (T, 24, 3) columns z, y, x; pelvis_deg (T, 3) pelvis (z, y, x) tilt in the
    template frame; lift_m (T,) extra pelvis height above the grounded pose; yaw_rad (T,) heading
    change relative to the person's base heading)``. ``gait_phase`` (T,) radians is required for
    walk/run (it follows the distance walked so feet do not slide).
    """
    t = np.asarray(t, dtype=float)
    T = len(t)
    E = np.zeros((T, NUM_JOINTS, 3))
    lift = np.zeros(T)
    yaw = np.zeros(T)
    a = p.amplitude
    w = 2.0 * np.pi * p.tempo
    ph0 = 2.0 * np.pi * p.phase
    pelvis = np.zeros((T, 3))
    if motion in ("walk", "run"):
        if gait_phase is None:
            gait_phase = w * 0.9 * t + ph0
        if motion == "walk":
            pelvis = _gait(E, gait_phase, hip_amp=21.0 * a, hip_mean=6.0, knee_swing=55.0 * a, knee_stance=12.0,
                           arm_amp=16.0 * a, elbow_mean=14.0, elbow_amp=10.0 * a, lean=4.0, twist=5.0 * a)
        else:
            pelvis = _gait(E, gait_phase, hip_amp=34.0 * a, hip_mean=14.0, knee_swing=95.0 * a, knee_stance=25.0,
                           arm_amp=32.0 * a, elbow_mean=78.0, elbow_amp=12.0, lean=10.0, twist=8.0 * a)
            lift = 0.05 * a * np.maximum(0.0, np.sin(2.0 * gait_phase + 0.5)) ** 2
    elif motion == "idle":
        _arms_down(E)
        s = np.sin(w * 0.18 * t + ph0)
        E[:, J["left_hip"], 0] = 2.0 * s
        E[:, J["right_hip"], 0] = 2.0 * s
        E[:, J["left_knee"], 2] = 3.0 + 3.0 * np.maximum(0, -s)
        E[:, J["right_knee"], 2] = 3.0 + 3.0 * np.maximum(0, s)
        E[:, J["spine3"], 2] = 1.5 * np.sin(w * 0.25 * t + ph0)  # breathing
        E[:, J["neck"], 1] = 25.0 * a * np.sin(w * 0.08 * t + 1.3 * ph0)  # looking around
        E[:, J["neck"], 2] = 5.0 + 5.0 * np.sin(w * 0.05 * t + ph0)
        E[:, J["left_elbow"], 1] = -12.0 - 6.0 * np.sin(w * 0.1 * t + ph0)
        pelvis[:, 0] = -2.0 * s
        yaw = 0.15 * np.sin(w * 0.03 * t + ph0)
    elif motion == "wave":
        _arms_down(E)
        osc = np.sin(w * 1.8 * t + ph0)
        sides = (("right", 1.0), ("left", -1.0)) if p.both_hands else (("right", 1.0),)
        for side, sign in sides:
            E[:, J[f"{side}_shoulder"], 0] = sign * (-40.0 * a)  # upper arm raised ~40 deg above horizontal
            E[:, J[f"{side}_shoulder"], 2] = -15.0
            E[:, J[f"{side}_elbow"], 1] = sign * 20.0
            E[:, J[f"{side}_elbow"], 0] = sign * (-(60.0 + 25.0 * a * osc))  # forearm up and waving
            E[:, J[f"{side}_wrist"], 0] = sign * (-10.0 * osc)
        E[:, J["spine3"], 0] = 3.0 * osc
        E[:, J["neck"], 1] = 8.0 * np.sin(w * 0.2 * t + ph0)
    elif motion == "squat":
        u = (p.tempo * t / 3.0 + p.phase) % 1.0
        c = a * 0.5 * (1.0 - np.cos(2.0 * np.pi * u))
        _arms_down(E)
        for side in ("left", "right"):
            E[:, J[f"{side}_hip"], 2] = -100.0 * c
            E[:, J[f"{side}_knee"], 2] = 115.0 * c
            E[:, J[f"{side}_ankle"], 2] = -22.0 * c
            E[:, J[f"{side}_shoulder"], 2] = -80.0 * c  # arms forward for balance
        E[:, J["left_hip"], 0] = 8.0 * c
        E[:, J["right_hip"], 0] = -8.0 * c
        E[:, J["spine1"], 2] = 25.0 * c
        E[:, J["spine2"], 2] = 8.0 * c
        E[:, J["neck"], 2] = -20.0 * c
    elif motion == "jump":
        u = (p.tempo * t / 1.6 + p.phase) % 1.0
        crouch = _smooth_bump(u, 0.0, 0.44) * (u < 0.33) + (u >= 0.33) * (u < 0.44) * _smoothstep(0.44 - u, 0.0, 0.11)
        crouch = crouch * 0.9 + 0.6 * _smooth_bump(u, 0.62, 0.9)
        flight = (u >= 0.44) & (u < 0.66)
        s = (u - 0.44) / 0.22
        lift = np.where(flight, 4.0 * 0.22 * a * s * (1.0 - s), 0.0)
        _arms_down(E)
        for side in ("left", "right"):
            E[:, J[f"{side}_hip"], 2] = -75.0 * crouch
            E[:, J[f"{side}_knee"], 2] = 100.0 * crouch + 10.0 * flight
            E[:, J[f"{side}_ankle"], 2] = -25.0 * crouch + 25.0 * flight
            E[:, J[f"{side}_shoulder"], 2] = 40.0 * crouch - 140.0 * flight * a * np.sin(np.pi * np.clip(s, 0, 1))
        E[:, J["spine1"], 2] = 28.0 * crouch
        E[:, J["neck"], 2] = -15.0 * crouch
    elif motion == "dance":
        beat = w * 1.0 * t + ph0  # ~1 Hz bars, steps on the beat
        E[:, J["left_shoulder"], 0] = -80.0 + 70.0 * a * (0.5 + 0.5 * np.sin(beat))
        E[:, J["right_shoulder"], 0] = 80.0 - 70.0 * a * (0.5 - 0.5 * np.sin(beat))
        E[:, J["left_shoulder"], 2] = -30.0 * a * np.sin(0.5 * beat)
        E[:, J["right_shoulder"], 2] = 30.0 * a * np.sin(0.5 * beat)
        E[:, J["left_elbow"], 1] = -(50.0 + 30.0 * np.sin(2 * beat))
        E[:, J["right_elbow"], 1] = 50.0 + 30.0 * np.sin(2 * beat + 1.0)
        step = np.sin(beat)
        E[:, J["left_hip"], 2] = -18.0 * a * np.maximum(0.0, step)
        E[:, J["left_knee"], 2] = 10.0 + 30.0 * a * np.maximum(0.0, step)
        E[:, J["right_hip"], 2] = -18.0 * a * np.maximum(0.0, -step)
        E[:, J["right_knee"], 2] = 10.0 + 30.0 * a * np.maximum(0.0, -step)
        E[:, J["left_hip"], 0] = 6.0 * step
        E[:, J["right_hip"], 0] = 6.0 * step
        E[:, J["spine2"], 0] = -8.0 * a * step
        E[:, J["spine3"], 1] = 12.0 * np.sin(0.5 * beat)
        E[:, J["neck"], 0] = 10.0 * np.sin(2 * beat)
        pelvis[:, 0] = 8.0 * a * step
        lift = 0.025 * np.maximum(0.0, np.sin(2 * beat)) ** 2  # small hops on the beat
        yaw = 0.6 * np.sin(w * 0.08 * t + ph0)
    elif motion == "sit":
        u = (p.tempo * t / 9.0 + p.phase) % 1.0
        c = _smoothstep(u, 0.12, 0.3) * (1.0 - _smoothstep(u, 0.72, 0.88))
        trans = _smooth_bump(u, 0.12, 0.3) + _smooth_bump(u, 0.72, 0.88)
        _arms_down(E)
        for side, sign in (("left", -1.0), ("right", 1.0)):
            E[:, J[f"{side}_hip"], 2] = -88.0 * c
            E[:, J[f"{side}_knee"], 2] = 92.0 * c
            E[:, J[f"{side}_shoulder"], 2] = -35.0 * c
            E[:, J[f"{side}_elbow"], 1] = sign * (10.0 + 55.0 * c)
        E[:, J["left_hip"], 0] = 6.0 * c
        E[:, J["right_hip"], 0] = -6.0 * c
        E[:, J["spine1"], 2] = 5.0 * c + 30.0 * trans
        E[:, J["neck"], 2] = 5.0 - 10.0 * trans
    elif motion in ("freestyle", "wander"):
        pelvis, yaw = _procedural(E, t, gait_phase if motion == "wander" else None, p)
    else:  # pragma: no cover - validated by PersonSpec
        raise ValueError(motion)
    return E, pelvis, lift, yaw


# (joint, column, centre deg, amplitude deg) of the procedural motions; columns z, y, x as in motion_euler
_PROCEDURAL_DOF = (
    ("left_shoulder", 0, -75.0, 25.0), ("right_shoulder", 0, 75.0, 25.0),
    ("left_shoulder", 2, -10.0, 45.0), ("right_shoulder", 2, -10.0, 45.0),
    ("left_shoulder", 1, 0.0, 25.0), ("right_shoulder", 1, 0.0, 25.0),
    ("left_elbow", 1, -45.0, 40.0), ("right_elbow", 1, 45.0, 40.0),
    ("spine1", 2, 6.0, 10.0), ("spine3", 1, 0.0, 15.0), ("spine2", 0, 0.0, 8.0),
    ("neck", 1, 0.0, 25.0), ("neck", 2, 5.0, 12.0),
)


def _smooth_signal(rng, t, tempo, n=3, lo=0.15, hi=1.2):
    """A random smooth signal in [-1, 1]: the normalised sum of ``n`` sinusoids of random frequency (Hz, in
    [lo, hi] x tempo) and phase."""
    f = rng.uniform(lo, hi, n) * tempo
    ph = rng.uniform(0.0, 2.0 * np.pi, n)
    a = rng.uniform(0.3, 1.0, n)
    return (a[:, None] * np.sin(2.0 * np.pi * f[:, None] * t[None] + ph[:, None])).sum(0) / a.sum()


def _procedural(E, t, gait_phase, p: MotionParams):
    """Fill ``E`` with a procedural motion: every degree of freedom of :data:`_PROCEDURAL_DOF` an independent
    random smooth signal (seeded by the person's phase), legs either shifting weight in place (``gait_phase``
    None: "freestyle", with slow turns) or stepping with random per-joint harmonics locked to ``gait_phase``
    ("wander") -> (pelvis_deg (T, 3), yaw_rad (T,)). A generator unrelated to the scripted curves above."""
    rng = np.random.default_rng(int(p.phase * 2**31) + 7919)
    a = p.amplitude
    for name, col, centre, amp in _PROCEDURAL_DOF:
        E[:, J[name], col] = centre + a * amp * _smooth_signal(rng, t, p.tempo)
    yaw = np.zeros(len(t))
    if gait_phase is None:
        for side in ("left", "right"):
            bend = 0.5 + 0.5 * _smooth_signal(rng, t, p.tempo, lo=0.1, hi=0.5)
            E[:, J[f"{side}_hip"], 2] = -25.0 * a * bend + 5.0 * _smooth_signal(rng, t, p.tempo)
            E[:, J[f"{side}_knee"], 2] = 40.0 * a * bend
            E[:, J[f"{side}_ankle"], 2] = -10.0 * a * bend
            E[:, J[f"{side}_hip"], 0] = (1.0 if side == "left" else -1.0) * 8.0 * _smooth_signal(rng, t, p.tempo)
        yaw = 1.2 * _smooth_signal(rng, t, p.tempo, lo=0.03, hi=0.12)
    else:
        h = rng.uniform(0.0, 0.35, 3)  # harmonic weights
        q = rng.uniform(0.0, 2.0 * np.pi, 3)
        for side, ph in (("left", gait_phase), ("right", gait_phase + np.pi)):
            wave = np.sin(ph) + h[0] * np.sin(2 * ph + q[0])
            swing = np.maximum(0.0, np.cos(ph + 0.3 * h[1])) ** (1.0 + h[2])
            E[:, J[f"{side}_hip"], 2] = -(rng.uniform(2.0, 10.0) + rng.uniform(15.0, 28.0) * a * wave)
            E[:, J[f"{side}_knee"], 2] = 5.0 + rng.uniform(40.0, 70.0) * a * swing
            E[:, J[f"{side}_ankle"], 2] = -rng.uniform(4.0, 12.0) * np.sin(ph + q[1])
    pelvis = np.stack([3.0 * _smooth_signal(rng, t, p.tempo), 6.0 * _smooth_signal(rng, t, p.tempo),
                       3.0 * _smooth_signal(rng, t, p.tempo)], axis=-1)
    return pelvis, yaw


def euler_to_theta(euler_deg: np.ndarray) -> np.ndarray:
    """(..., 3) extrinsic z, y, x Euler angles in degrees -> axis-angle (..., 3) radians, ``R = Rx Ry Rz``."""
    e = np.asarray(euler_deg, dtype=float)
    rv = Rotation.from_euler("zyx", e.reshape(-1, 3) * _DEG).as_rotvec()
    return rv.reshape(e.shape)
