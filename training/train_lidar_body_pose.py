"""Train the v5 LiDAR pose model: v4's joint network plus a body-pose head (dev-only: needs PyTorch).

    pip install torch==2.13.0 onnx     # the CPU build; never imported at run time
    python training/train_lidar_body_pose.py --train-scenes 12000 --test-scenes 800 --cache DATA5.npz \\
        --features-cache FEATS5.npz --epochs 6 --out lidar_pose.onnx

v5 keeps the committed v4 network (``--base``, default ``freecap_core/models/lidar_pose_v4.onnx``) as it
is -- its weights are read from the ONNX file and frozen, so v5's joints are v4's to the bit -- and
adds a head that predicts the SMPL body pose from v4's pooled features and its joint head's hidden
layer (384 + 512 -> 256 -> 256 -> 24 x (6 + 1)): per joint a rotation in the 6-D form of Zhou et al. (the
first two columns of the rotation matrix, Gram-Schmidt at run time) and an expected angular error
``body_pose_sigma`` (radians). Row 0 is the orientation of the template (y up, facing +z) in the
normalised frame of :func:`freecap_core.lidar_people.normalise_points`; rows 1-23 are the local
rotations of :func:`freecap_core.kinematics.forward_kinematics`.

Data: the scenes of ``train_lidar_pose.make_scene_samples`` (the scan simulator's posed people,
their true local rotations ``theta`` included -- the twists the synthetic people really have),
seeds ``seed * 10^7 + k`` for training and ``seed * 10^7 + 5 * 10^6 + k`` for the test split.
The frozen network's features are computed once for each person and its left/right mirror image
(the mirrored pose: rows swapped left/right, local rotations conjugated by the template mirror
``diag(-1, 1, 1)``, the orientation ``diag(1, -1, 1) R diag(-1, 1, 1)``).

Loss: mean Frobenius distance of the predicted rotation matrices to the true ones, plus the
Laplace negative log-likelihood ``a / sigma + log sigma`` of the (detached) geodesic angle ``a``,
so ``sigma`` learns the expected error per joint and person. AdamW, cosine schedule over
``--epochs``, full float32; reproducible from ``--seed`` (and the ``--base`` file).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "training"))

from freecap_core.skeleton import SMPL_MIRROR  # noqa: E402

#: world (normalised-frame) and template mirrors of the left/right mirror image
MIRROR_WORLD = np.diag([1.0, -1.0, 1.0])
MIRROR_TEMPLATE = np.diag([-1.0, 1.0, 1.0])


def rotvec_to_matrix_np(rv: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(rv.reshape(-1, 3)).as_matrix().reshape(rv.shape[:-1] + (3, 3))


def mirror_rotations(R: np.ndarray) -> np.ndarray:
    """Rotations (B, 24, 3, 3) of the left/right mirror image (see the module docstring)."""
    out = MIRROR_TEMPLATE @ R[:, SMPL_MIRROR] @ MIRROR_TEMPLATE
    out[:, 0] = MIRROR_WORLD @ R[:, 0] @ MIRROR_TEMPLATE
    return out


def load_data(args):
    import train_lidar_pose as base

    cache = Path(args.cache) if args.cache else None
    if cache is not None and cache.is_file():
        z = np.load(cache)
        return {k: z[k] for k in z.files}
    t0 = time.time()
    mix = dict(rosette_p=args.rosette_mix, sparse_p=args.sparse_mix)
    tr = base.build_dataset(args.seed * 10_000_000, args.train_scenes, args.store_points, args.workers, args.arm_mix,
                            **mix)
    print(f"train data: {len(tr[0])} persons in {time.time() - t0:.0f} s", file=sys.stderr, flush=True)
    te = base.build_dataset(args.seed * 10_000_000 + 5_000_000, args.test_scenes, args.store_points, args.workers,
                            args.arm_mix, **mix)
    d = dict(Xtr=tr[0], Ytr=tr[1], btr=tr[2], rtr=tr[3], Ttr=tr[4], Xte=te[0], Yte=te[1], bte=te[2], rte=te[3],
             Tte=te[4], data_s=np.array(time.time() - t0))
    if cache is not None:
        np.savez(cache, **d)
    return d


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--train-scenes", type=int, default=12000)
    ap.add_argument("--test-scenes", type=int, default=800)
    ap.add_argument("--store-points", type=int, default=96)
    ap.add_argument("--arm-mix", type=float, default=0.4)
    ap.add_argument("--rosette-mix", type=float, default=0.0, help="as train_lidar_pose.py: solid-state rosette scenes")
    ap.add_argument("--sparse-mix", type=float, default=0.0, help="as train_lidar_pose.py: sparse standing people")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--cache", default=None)
    ap.add_argument("--data-only", action="store_true")
    ap.add_argument("--train-persons", type=int, default=None,
                    help="train on the first N people of the data's train split only (the head needs fewer than "
                         "the joint network; all by default)")
    ap.add_argument("--base", default=str(ROOT / "freecap_core/models/lidar_pose_v4.onnx"),
                    help="the v4 model whose network v5 keeps (committed as lidar_pose_v4.onnx)")
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--version", type=int, default=5, help="the model version written to the sidecar")
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--hidden", type=int, default=256, help="width of the body-pose head's hidden layers")
    ap.add_argument("--features-cache", default=None,
                    help="npz to keep the frozen network's features in (reused when it exists)")
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "freecap_core/models/lidar_pose.onnx"))
    args = ap.parse_args(argv)
    t0 = time.time()
    d = load_data(args)
    if args.train_persons is not None:
        d = {k: (v[:args.train_persons] if k in ("Xtr", "Ytr", "btr", "rtr", "Ttr") else v) for k, v in d.items()}
    print(f"data: {len(d['Xtr'])} train / {len(d['Xte'])} test persons, {time.time() - t0:.0f} s",
          file=sys.stderr, flush=True)
    if args.data_only:
        return 0
    from lidar_body_pose_net import train_and_export

    return train_and_export(args, d, t0, argv)


if __name__ == "__main__":
    raise SystemExit(main())
