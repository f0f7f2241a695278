"""BVH (Biovision Hierarchy) motion files for the SMPL-24 skeleton: a writer and a reader.

Axis convention (see ``docs/exports.md``)
-----------------------------------------
FreeCap's world is the LiDAR frame: z up, x forward, y left, metres. BVH files are by
convention y-up, so the file holds every world vector ``v`` as ``R_BVH_FROM_WORLD @ v``,
a rotation of -90 degrees about x::

    bvh_x = world_x,   bvh_y = world_z (up),   bvh_z = -world_y

This is exactly the inverse of Blender's default BVH import axis conversion
(``axis_forward='-Z', axis_up='Y'``), so Blender imports a FreeCap BVH upright with every joint
back at its FreeCap world position (``tests/services/test_blender_bvh.py`` checks this to
1 mm). Unity's BVH importers and MotionBuilder also assume y-up.

Because the SMPL template is itself y-up (facing +z, see ``docs/conventions.md``), the rest
offsets are written unchanged and only the root's rotation and translation are turned:
``R_root_bvh = R_BVH_FROM_WORLD @ R(theta[0])``, ``root_bvh = R_BVH_FROM_WORLD @ trans``. All
other joints keep their SMPL local rotations.

Units: lengths in the file are centimetres by default (``units="cm"``, the BVH norm of
MotionBuilder/Maya; import into Blender with scale 0.01 to get metres) or metres
(``units="m"``). Angles are degrees. Each joint has three rotation channels in the order
``Zrotation Xrotation Yrotation`` (``R = Rz @ Rx @ Ry``, intrinsic); the root has
``Xposition Yposition Zposition`` first.

Leaf joints (head, feet, hands) end in an ``End Site`` whose offset is a short stub in the
template's rest direction (top of the head, toes, finger tips); it carries no motion.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import FrameError, ShapeError, check_array
from .geometry import matrix_to_rotvec, rotvec_to_matrix_scipy
from .humanoid import MIXAMO_JOINT_NAMES
from .skeleton import NUM_JOINTS, SMPL_JOINT_NAMES, SMPL_PARENTS

#: Rotation (3, 3) taking FreeCap world vectors (z up) into the BVH file frame (y up): -90 deg about x.
R_BVH_FROM_WORLD = Rotation.from_euler("x", -90, degrees=True).as_matrix()

#: Metres -> file units.
UNIT_SCALE = {"cm": 100.0, "m": 1.0}

#: End Site stubs of the leaf joints as fractions of body height, in the y-up rest frame.
_END_SITES_PER_H = {
    15: (0.0, 0.10, 0.0),     # head -> top of the head (1.0 H)
    10: (0.0, 0.0, 0.06),     # left_foot -> toes
    11: (0.0, 0.0, 0.06),     # right_foot -> toes
    22: (0.05, 0.0, 0.0),     # left_hand -> finger tips
    23: (-0.05, 0.0, 0.0),    # right_hand -> finger tips
}

_AXES = {"X": 0, "Y": 1, "Z": 2}


@dataclass(frozen=True)
class BvhMotion:
    """A parsed BVH file, in the file's own frame and units.

    joint_names (J,); parents (J,) int64, -1 for the root; offsets (J, 3) rest offsets from
    the parent (file units, BVH frame); channels: per joint the channel names in file order
    (e.g. ``("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")``);
    end_sites: (joint index, (3,) offset) per End Site; frame_time_s the sampling interval (s);
    motion (F, C) the raw channel values (file units and degrees), C = total channel count.
    """

    joint_names: tuple[str, ...]
    parents: np.ndarray
    offsets: np.ndarray
    channels: tuple[tuple[str, ...], ...]
    end_sites: tuple[tuple[int, np.ndarray], ...]
    frame_time_s: float
    motion: np.ndarray

    @property
    def num_frames(self) -> int:
        return int(self.motion.shape[0])

    def channel_slices(self) -> list[slice]:
        """Column range of each joint's channels in :attr:`motion`."""
        out, start = [], 0
        for ch in self.channels:
            out.append(slice(start, start + len(ch)))
            start += len(ch)
        return out


def offsets_from_bone_lengths(bone_lengths_m: np.ndarray, height_m: float = 1.70) -> np.ndarray:
    """Rest offsets (24, 3) metres with the template's directions and the given bone lengths.

    bone_lengths_m (23,) metres, e.g. the fuser's per-track estimate (``FusedPersons.bone_lengths``);
    bone b ends at joint b + 1. Directions come from ``template_offsets(height_m)``.
    """
    from .skeleton import template_offsets

    bl = check_array("bone_lengths_m", bone_lengths_m, shape=(NUM_JOINTS - 1,))
    if np.any(bl <= 0):
        raise ShapeError("bone_lengths_m: every bone length must be > 0 metres")
    t = template_offsets(height_m)
    d = t[1:] / np.linalg.norm(t[1:], axis=-1, keepdims=True)
    out = np.zeros((NUM_JOINTS, 3))
    out[1:] = d * bl[:, None]
    return out


def _children(parents: np.ndarray) -> list[list[int]]:
    ch: list[list[int]] = [[] for _ in range(len(parents))]
    for j in range(1, len(parents)):
        ch[int(parents[j])].append(j)
    return ch


def _dfs_order(children: list[list[int]]) -> list[int]:
    out: list[int] = []
    stack = [0]
    while stack:
        j = stack.pop()
        out.append(j)
        stack.extend(reversed(children[j]))
    return out


def _fmt(values: np.ndarray, decimals: int) -> str:
    return " ".join(f"{v:.{decimals}f}" for v in values)


def write_bvh(
    *,
    theta: np.ndarray,
    trans_m: np.ndarray,
    offsets_m: np.ndarray,
    frame_time_s: float,
    units: str = "cm",
    height_m: float = 1.70,
    decimals: int | None = None,
    joint_names: tuple[str, ...] = SMPL_JOINT_NAMES,
) -> str:
    """BVH text of one person's motion on the SMPL-24 hierarchy.

    theta (F, 24, 3) axis-angle radians (SMPL local rotations, theta[:, 0] the global
    orientation in the z-up world); trans_m (F, 3) pelvis position, metres, world frame;
    offsets_m (24, 3) rest offsets parent -> child, metres (``template_offsets(height,
    bone_scale)`` or :func:`offsets_from_bone_lengths`); frame_time_s the interval between
    frames (1 / capture rate), seconds; units "cm" or "m" for lengths in the file;
    height_m sizes the End Site stubs only; decimals per number (default 6 in cm, 8 in m:
    0.01 um either way); joint_names (24,) the names written, in SMPL order (default SMPL's;
    :data:`~freecap_core.humanoid.MIXAMO_JOINT_NAMES` for a Mixamo/Unity humanoid: the same tree,
    rest pose and axes, see ``docs/exports.md``).

    Joint positions decoded from the file (:func:`bvh_joint_positions`) equal
    ``R_BVH_FROM_WORLD @ forward_kinematics(theta, trans_m, offsets_m)`` times the unit scale.
    """
    th = check_array("theta", theta, shape=(None, NUM_JOINTS, 3))
    n = th.shape[0]
    tr = check_array("trans_m", trans_m, shape=(n, 3))
    off = check_array("offsets_m", offsets_m, shape=(NUM_JOINTS, 3))
    if n == 0:
        raise ShapeError("theta: a BVH needs at least one frame, got 0")
    if not np.isfinite(frame_time_s) or frame_time_s <= 0:
        raise ShapeError(f"frame_time_s: must be > 0 seconds, got {frame_time_s!r}")
    if units not in UNIT_SCALE:
        raise ShapeError(f"units: {units!r} is not one of {sorted(UNIT_SCALE)}")
    names = tuple(joint_names)
    if len(names) != NUM_JOINTS or len(set(names)) != NUM_JOINTS or any(not n or any(c.isspace() for c in n)
                                                                        for n in names):
        raise ShapeError("joint_names: 24 distinct names without white space, in SMPL order")
    scale = UNIT_SCALE[units]
    if decimals is None:
        decimals = 6 if units == "cm" else 8

    rot = rotvec_to_matrix_scipy(th)  # (F, 24, 3, 3)
    rot[:, 0] = R_BVH_FROM_WORLD @ rot[:, 0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # gimbal lock: the angles still compose to R
        eul = Rotation.from_matrix(rot.reshape(-1, 3, 3)).as_euler("ZXY", degrees=True).reshape(n, NUM_JOINTS, 3)
    root = (tr @ R_BVH_FROM_WORLD.T) * scale
    children = _children(SMPL_PARENTS)
    order = _dfs_order(children)  # the file lists joints depth-first; channels follow that order
    motion = np.concatenate([root, eul[:, order].reshape(n, -1)], axis=1)  # (F, 3 + 72)
    lines = ["HIERARCHY"]

    def emit(j: int, depth: int) -> None:
        ind = "\t" * depth
        kind = "ROOT" if j == 0 else "JOINT"
        lines.append(f"{ind}{kind} {names[j]}")
        lines.append(f"{ind}{{")
        lines.append(f"{ind}\tOFFSET {_fmt(off[j] * scale, decimals)}")
        if j == 0:
            lines.append(f"{ind}\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation")
        else:
            lines.append(f"{ind}\tCHANNELS 3 Zrotation Xrotation Yrotation")
        for c in children[j]:
            emit(c, depth + 1)
        if not children[j]:
            stub = np.asarray(_END_SITES_PER_H.get(j, (0.0, 0.05, 0.0))) * height_m * scale
            lines.append(f"{ind}\tEnd Site")
            lines.append(f"{ind}\t{{")
            lines.append(f"{ind}\t\tOFFSET {_fmt(stub, decimals)}")
            lines.append(f"{ind}\t}}")
        lines.append(f"{ind}}}")

    emit(0, 0)
    lines.append("MOTION")
    lines.append(f"Frames: {n}")
    lines.append(f"Frame Time: {frame_time_s:.8f}")
    body = "\n".join(_fmt(row, decimals) for row in motion)
    return "\n".join(lines) + "\n" + body + "\n"


def read_bvh(text: str) -> BvhMotion:
    """Parse BVH text (any hierarchy, any channel order) into a :class:`BvhMotion`.

    Raises :class:`~freecap_core.errors.FrameError` naming the line that is malformed.
    """
    tokens = text.split()
    pos = 0

    def take(expect: str | None = None) -> str:
        nonlocal pos
        if pos >= len(tokens):
            raise FrameError(f"BVH: unexpected end of file (expected {expect or 'more data'})")
        tok = tokens[pos]
        pos += 1
        if expect is not None and tok != expect:
            raise FrameError(f"BVH: expected {expect!r}, found {tok!r} at token {pos}")
        return tok

    def take_floats(k: int) -> np.ndarray:
        nonlocal pos
        try:
            vals = np.array([float(t) for t in tokens[pos:pos + k]])
        except ValueError as exc:
            raise FrameError(f"BVH: bad number near token {pos} ({exc})") from None
        if len(vals) != k:
            raise FrameError(f"BVH: expected {k} numbers at token {pos}, file ends")
        pos += k
        return vals

    names: list[str] = []
    parents: list[int] = []
    offsets: list[np.ndarray] = []
    channels: list[tuple[str, ...]] = []
    end_sites: list[tuple[int, np.ndarray]] = []

    take("HIERARCHY")
    stack: list[int] = []
    kind = take("ROOT")
    while True:
        if kind in ("ROOT", "JOINT"):
            name = take()
            take("{")
            j = len(names)
            names.append(name)
            parents.append(stack[-1] if stack else -1)
            take("OFFSET")
            offsets.append(take_floats(3))
            take("CHANNELS")
            try:
                k = int(take())
            except ValueError:
                raise FrameError(f"BVH: joint {name}: channel count is not an integer") from None
            chans = tuple(take() for _ in range(k))
            for c in chans:
                if len(c) != 9 or c[0] not in _AXES or c[1:] not in ("position", "rotation"):
                    raise FrameError(f"BVH: joint {name}: unknown channel {c!r}")
            channels.append(chans)
            stack.append(j)
        elif kind == "End":
            take("Site")
            take("{")
            take("OFFSET")
            if not stack:
                raise FrameError("BVH: End Site outside any joint")
            end_sites.append((stack[-1], take_floats(3)))
            take("}")
        elif kind == "}":
            if not stack:
                raise FrameError("BVH: unbalanced '}' in HIERARCHY")
            stack.pop()
            if not stack:
                break
        else:
            raise FrameError(f"BVH: unexpected {kind!r} in HIERARCHY at token {pos}")
        kind = take()

    take("MOTION")
    take("Frames:")
    try:
        n_frames = int(take())
    except ValueError:
        raise FrameError("BVH: 'Frames:' is not followed by an integer") from None
    take("Frame")
    take("Time:")
    frame_time = float(take_floats(1)[0])
    n_ch = sum(len(c) for c in channels)
    data = take_floats(n_frames * n_ch).reshape(n_frames, n_ch)
    if not np.all(np.isfinite(data)):
        raise FrameError("BVH: motion data contains NaN or inf")
    return BvhMotion(
        joint_names=tuple(names),
        parents=np.array(parents, dtype=np.int64),
        offsets=np.array(offsets),
        channels=tuple(channels),
        end_sites=tuple(end_sites),
        frame_time_s=frame_time,
        motion=data,
    )


def _local_transforms(motion: BvhMotion) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame local rotations (F, J, 3, 3) and translations (F, J, 3) (file units)."""
    f = motion.num_frames
    j_count = len(motion.joint_names)
    rots = np.broadcast_to(np.eye(3), (f, j_count, 3, 3)).copy()
    trans = np.broadcast_to(motion.offsets, (f, j_count, 3)).copy()
    for j, (chans, sl) in enumerate(zip(motion.channels, motion.channel_slices())):
        vals = motion.motion[:, sl]
        rot_axes = "".join(c[0] for c in chans if c.endswith("rotation"))
        rot_cols = [i for i, c in enumerate(chans) if c.endswith("rotation")]
        pos_cols = [(i, _AXES[c[0]]) for i, c in enumerate(chans) if c.endswith("position")]
        if pos_cols:
            t = np.zeros((f, 3))
            for i, ax in pos_cols:
                t[:, ax] = vals[:, i]
            trans[:, j] = t  # a position channel replaces the offset (BVH semantics)
        if rot_axes:
            rots[:, j] = Rotation.from_euler(rot_axes.upper(), vals[:, rot_cols], degrees=True).as_matrix()
    return rots, trans


def bvh_joint_positions(motion: BvhMotion, *, return_rotations: bool = False):
    """Joint positions (F, J, 3) in the file's frame and units, by BVH forward kinematics.

    ``p_j = p_parent + G_parent @ t_j`` and ``G_j = G_parent @ R_j``, where ``t_j`` is the
    joint's offset (or its position channels) and ``R_j`` its channel rotations composed in
    file order. With ``return_rotations`` also the global rotations (F, J, 3, 3).
    The loop runs over joints (parents precede children in a BVH) and is vectorised over frames.
    """
    rots, trans = _local_transforms(motion)
    glob = np.empty_like(rots)
    pos = np.empty_like(trans)
    for j, p in enumerate(motion.parents):
        if p < 0:
            glob[:, j] = rots[:, j]
            pos[:, j] = trans[:, j]
        else:
            glob[:, j] = glob[:, p] @ rots[:, j]
            pos[:, j] = pos[:, p] + np.einsum("fij,fj->fi", glob[:, p], trans[:, j])
    if return_rotations:
        return pos, glob
    return pos


@dataclass(frozen=True)
class SmplMotion:
    """SMPL-24 motion decoded from a FreeCap BVH, back in FreeCap's world frame.

    theta (F, 24, 3) axis-angle radians; trans_m (F, 3) pelvis, metres world; offsets_m
    (24, 3) rest offsets, metres; joints_m (F, 24, 3) world positions, metres;
    frame_time_s seconds.
    """

    theta: np.ndarray
    trans_m: np.ndarray
    offsets_m: np.ndarray
    joints_m: np.ndarray
    frame_time_s: float


def bvh_to_smpl(motion: BvhMotion, *, units: str = "cm") -> SmplMotion:
    """Undo :func:`write_bvh`: the SMPL-24 pose, translation and joints in the z-up world, metres.

    The file must have the SMPL-24 joints by SMPL or by Mixamo name (the humanoid export), in any
    order; ``units`` is the file's length unit ("cm" or "m").
    """
    if units not in UNIT_SCALE:
        raise ShapeError(f"units: {units!r} is not one of {sorted(UNIT_SCALE)}")
    index = {n: i for i, n in enumerate(motion.joint_names)}
    names = MIXAMO_JOINT_NAMES if MIXAMO_JOINT_NAMES[0] in index else SMPL_JOINT_NAMES
    missing = [n for n in names if n not in index]
    if missing:
        raise FrameError(f"BVH: not an SMPL-24 or humanoid skeleton, missing joints {missing}")
    order = np.array([index[n] for n in names])
    scale = UNIT_SCALE[units]
    pos, _ = bvh_joint_positions(motion, return_rotations=True)
    rots, _ = _local_transforms(motion)
    rots = rots[:, order]
    rots[:, 0] = R_BVH_FROM_WORLD.T @ rots[:, 0]
    joints = (pos[:, order] @ R_BVH_FROM_WORLD) / scale
    return SmplMotion(
        theta=matrix_to_rotvec(rots),
        trans_m=joints[:, 0].copy(),
        offsets_m=motion.offsets[order] / scale * (np.arange(NUM_JOINTS) > 0)[:, None],
        joints_m=joints,
        frame_time_s=motion.frame_time_s,
    )


__all__ = [
    "R_BVH_FROM_WORLD", "UNIT_SCALE", "BvhMotion", "SmplMotion", "write_bvh", "read_bvh",
    "bvh_joint_positions", "bvh_to_smpl", "offsets_from_bone_lengths",
]
