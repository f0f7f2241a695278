"""Train the LiDAR pose model's joint network (v4) and export it to ONNX (dev-only: needs PyTorch).

v4 is committed as ``freecap_core/models/lidar_pose_v4.onnx``; the default model v5 keeps this network and
adds a body-pose head (``training/train_lidar_body_pose.py``).

    pip install torch==2.13.0          # the CPU build; never imported at run time
    # the committed v4 (docs/lidar.md): one run, data included, 35.9 min on the 2-core dev machine
    python training/train_lidar_pose.py --train-scenes 40000 --test-scenes 2000 --cache DATA.npz \
        --num-points 96 --max-epochs 32 --minutes 55 --lr 3e-3 --checkpoint ckpt.pt --out lidar_pose.onnx

    # v6 (docs/experiments/lidar-v6-2026-12-21d.md): v4 fine-tuned on data with rosette scans and sparse people
    python training/train_lidar_pose.py --seed 6 --train-scenes 24000 --test-scenes 1200 --store-points 96 \
        --rosette-mix 0.35 --sparse-mix 0.2 --cache DATA6.npz --init-onnx freecap_core/models/lidar_pose_v4.onnx \
        --max-epochs 4 --minutes 120 --lr 1e-3 --checkpoint ckpt6.pt --out lidar_pose_v6_joints.onnx

Data: scans made by FreeCap's own simulator (:mod:`freecap_core.lidar_pose`: sphere-swept SMPL
bodies ray-cast by a spinning multi-beam LiDAR), many people per scene (occluding each other),
facing every way, heights 1.5-1.95 m, builds 0.85-1.2 with per-part shape factors and body
proportions, the pose kinds of ``POSE_KINDS`` (walk, run, stand, gesture, crouch, step, random)
with independently drawn arms for ``--arm-mix`` of the walk/stand/crouch/step poses, ranges
1.5-22 m, sensor heights 0.6-3.0 m, 16/32/64/128 beams, azimuth steps 0.1-0.35 deg, range noise
and dropout; ``--rosette-mix`` of the scenes instead scanned by a solid-state rosette (Livox-like,
its field of view, prism rates, point rate and integration time drawn per scene,
:func:`freecap_core.lidar_scan_sim.random_rosette_config`) with the people inside its view, and
``--sparse-mix`` of them with standing or gesturing people 12-25 m out. Each person is preprocessed exactly as at run time (points > 0.08 m above the
ground, :func:`freecap_core.lidar_people.normalise_points`, ``--store-points`` samples kept,
the first ``--num-points`` used). The test split is drawn from a disjoint seed stream (other
people, poses and sensor placements) and reported per beam count and range bin in the sidecar
JSON, with and without test-time mirror averaging (the better one sets ``test_time_mirror``).

Network: a two-stage PointNet (per-point MLP 3-64-128, max-pool, the global feature concatenated
back onto every point, MLP 256-256-256, max-pool, both pooled features into a head 384-512-72)
regressing the 24 joints in the normalised frame. Loss: mean per-joint Euclidean error; mirror
augmentation (y -> -y with left/right joints swapped) and 5 mm point jitter; AdamW with a
cosine learning rate over the epochs; bf16 autocast where the CPU runs it natively
(``--precision``). Reproducible from ``--seed`` (``--auto-epochs`` picks the epoch count from the
machine's speed; pass ``--max-epochs`` for a fixed schedule).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from freecap_core.lidar_people import normalise_points  # noqa: E402
from freecap_core.lidar_pose import body_facing_xy, front_back_flip  # noqa: E402
from freecap_core.lidar_scan_sim import (  # noqa: E402
    ScanConfig,
    body_spheres,
    person_points,
    posed_people,
    random_bone_scale,
    random_build,
    random_rosette_config,
    scan_spheres,
)
from freecap_core.skeleton import SMPL_MIRROR  # noqa: E402

BEAMS = (16, 32, 64, 128)
BEAM_P = (0.2, 0.4, 0.2, 0.2)
#: the ``beams`` label of a solid-state rosette scan in the data and the sidecar's figures
ROSETTE = 0
GROUND_THRESHOLD_M = 0.08
#: sparse scenes (``--sparse-mix``): people far out, standing or gesturing (few points, facing hard)
SPARSE_RANGE_M = (12.0, 25.0)
SPARSE_KINDS = ("stand", "gesture")


def make_scene_samples(args):
    """One random scene -> list of (points (N, 3) normalised, joints (24, 3) normalised, beams (0: rosette),
    range, body pose (24, 3) local axis-angle radians with row 0 the orientation in the normalised frame).

    ``args``: seed, num_points, min_pts, arm_mix[, rosette_p, sparse_p]. With probability ``rosette_p``
    the scene is scanned by a solid-state rosette (:func:`random_rosette_config`, parameters drawn per
    scene) with the people inside its field of view; with ``sparse_p`` its people stand or gesture
    :data:`SPARSE_RANGE_M` out. Those two draws (and the rosette's parameters, the people's bearings
    in its view and the sparse ranges) come from a stream of their own, ``default_rng([seed, 24])``,
    so with both at 0 every scene is the one v4 was trained on.
    """
    seed, num_points, min_pts, arm_mix = args[:4]
    rosette_p, sparse_p = (args[4], args[5]) if len(args) > 4 else (0.0, 0.0)
    rng = np.random.default_rng(seed)
    extra = np.random.default_rng([seed, 24])
    rosette = rosette_p > 0 and extra.random() < rosette_p
    sparse = sparse_p > 0 and extra.random() < sparse_p
    beams = int(rng.choice(BEAMS, p=BEAM_P))
    cfg = ScanConfig(beams=beams, azimuth_res_deg=float(rng.choice([0.1, 0.2, 0.2, 0.35])),
                     range_noise_m=float(rng.uniform(0.005, 0.03)), dropout=float(rng.uniform(0.0, 0.08)))
    ground = -float(rng.uniform(0.6, 3.0))
    n = int(rng.integers(1, 6))
    # a cluster of people around one bearing, so some occlude others
    bearing = rng.uniform(-np.pi, np.pi)
    rr = rng.uniform(1.5, 22.0, n) ** 1.0
    rr = np.where(rng.random(n) < 0.5, rng.uniform(2.0, 16.0, n), rr)
    bb = bearing + rng.normal(0, 0.12, n)
    kinds = None
    if rosette:
        cfg = random_rosette_config(extra)
        beams = ROSETTE
        # the cluster's bearing inside the field of view (boresight +x)
        half_fov = 0.5 * np.deg2rad(cfg.fov_deg)
        bb = extra.uniform(-0.8, 0.8) * half_fov + (bb - bearing)
    if sparse:
        rr = extra.uniform(*SPARSE_RANGE_M, n)
        kinds = SPARSE_KINDS
    pos = np.c_[rr * np.cos(bb), rr * np.sin(bb)]
    joints, theta, heights = posed_people(rng, n, ground_z_m=ground, positions_xy=pos, arm_mix=arm_mix,
                                          bone_scale=random_bone_scale(rng, n), kinds=kinds)
    girth = rng.uniform(0.85, 1.2, n)
    c, r = body_spheres(joints, heights, girth, shape=random_build(rng, n))
    pts, lab = scan_spheres(c, r, ground_z_m=ground, config=cfg, rng=rng)
    sets, keep = [], []
    for p in range(n):
        pp = person_points(pts, lab, p, ground, GROUND_THRESHOLD_M)
        if len(pp) >= min_pts:
            sets.append(pp)
            keep.append(p)
    if not sets:
        return []
    # sampled in every case: the first --num-points of the stored samples must be a farthest-point sample
    norm, cent, yaw = normalise_points(sets, num_points, take_small_whole=False)
    cy, sy = np.cos(-yaw), np.sin(-yaw)
    out = []
    for i, p in enumerate(keep):
        j = joints[p] - cent[i]
        jl = np.c_[cy[i] * j[:, 0] - sy[i] * j[:, 1], sy[i] * j[:, 0] + cy[i] * j[:, 1], j[:, 2]]
        th = theta[p].copy()
        th[0] = (Rotation.from_rotvec([0.0, 0.0, -yaw[i]]) * Rotation.from_rotvec(th[0])).as_rotvec()
        out.append((norm[i], jl.astype(np.float32), beams, float(np.hypot(*cent[i, :2])), th.astype(np.float32)))
    return out


def build_dataset(first_seed, scenes, num_points, workers, arm_mix, min_pts=6, rosette_p=0.0, sparse_p=0.0):
    tasks = [(first_seed + k, num_points, min_pts, arm_mix, rosette_p, sparse_p) for k in range(scenes)]
    res, t0 = [], time.time()
    with mp.get_context("fork").Pool(workers) as pool:
        for r in pool.imap(make_scene_samples, tasks, chunksize=64):  # in order: the same data as map
            res.append(r)
            if len(res) % max(1, scenes // 10) == 0:
                print(f"  scenes {len(res)}/{scenes}, {time.time() - t0:.0f} s", file=sys.stderr, flush=True)
    flat = [s for r in res for s in r]
    X = np.stack([s[0] for s in flat]).astype(np.float32)
    Y = np.stack([s[1] for s in flat]).astype(np.float32)
    beams = np.array([s[2] for s in flat])
    rng_m = np.array([s[3] for s in flat])
    theta = np.stack([s[4] for s in flat]).astype(np.float32)
    return X, Y, beams, rng_m, theta


NET_WIDTHS = {"f1": (64, 128), "f2": (256, 256), "head": 512}


def describe_net(w=NET_WIDTHS) -> str:
    (a, b), (c, d), h = w["f1"], w["f2"], w["head"]
    return (f"two-stage PointNet 3-{a}-{b} | max | concat {2 * b}-{c}-{d} | max, concat the first max "
            f"({d + b}) | {d + b}-{h}-72")


def build_net(torch, nn, w=NET_WIDTHS):
    (a, b), (c, d), h = w["f1"], w["f2"], w["head"]

    class PointPose(nn.Module):
        """Per-point MLP, global max; global feature back onto every point, MLP, max; both maxima -> head."""

        def __init__(self):
            super().__init__()
            self.f1 = nn.Sequential(nn.Conv1d(3, a, 1), nn.BatchNorm1d(a), nn.ReLU(),
                                    nn.Conv1d(a, b, 1), nn.BatchNorm1d(b), nn.ReLU())
            self.f2 = nn.Sequential(nn.Conv1d(2 * b, c, 1), nn.BatchNorm1d(c), nn.ReLU(),
                                    nn.Conv1d(c, d, 1), nn.BatchNorm1d(d), nn.ReLU())
            self.head = nn.Sequential(nn.Linear(d + b, h), nn.BatchNorm1d(h), nn.ReLU(), nn.Linear(h, 72))

        def forward(self, points):
            x = points.transpose(1, 2)
            loc = self.f1(x)
            g = loc.max(dim=2, keepdim=True).values
            x = self.f2(torch.cat([loc, g.expand_as(loc)], dim=1))
            g2 = x.max(dim=2).values
            hidden = self.head[:-1](torch.cat([g2, g[:, :, 0]], dim=1))
            # the output layer always runs in float32: under bf16 autocast (training) the joints
            # would otherwise be rounded to ~4 mm at 1 m
            with torch.autocast("cpu", enabled=False):
                return self.head[-1](hidden.float()).view(-1, 24, 3)

    return PointPose()


def init_from_onnx(torch, net, path, x_calib):
    """Start ``net`` (:func:`build_net`) from an exported model's weights (e.g. v4's ONNX file, whose
    convolutions have their batch norms folded in): the convolutions get the folded weights and each
    of their batch norms is set to give back its input, scale and shift the per-channel std and mean
    of its input over ``x_calib`` (points (B, N, 3)) -- so the network answers as the file does, in
    evaluation mode and (up to batch statistics) in training mode; the head's linear layers and
    batch norm are copied. Returns the largest joint difference (m) to the file's answers on ``x_calib``."""
    sys.path.insert(0, str(ROOT / "training"))
    from lidar_body_pose_net import onnx_weights

    convs, gemms, bn = onnx_weights(path)
    layers = [(net.f1[0], net.f1[1]), (net.f1[3], net.f1[4]), (net.f2[0], net.f2[1]), (net.f2[3], net.f2[4])]
    acts = {}
    hooks = [cv.register_forward_hook(lambda m, i, o, k=k: acts.__setitem__(k, o.detach()))
             for k, (cv, _) in enumerate(layers)]
    with torch.no_grad():
        for (cv, norm), (w, b) in zip(layers, convs):
            cv.weight.copy_(torch.as_tensor(w))
            cv.bias.copy_(torch.as_tensor(b))
            norm.weight.fill_(1.0)
            norm.bias.zero_()
            norm.running_mean.zero_()
            norm.running_var.fill_(1.0 - norm.eps)
        lin, hbn, out = net.head[0], net.head[1], net.head[3]
        lin.weight.copy_(torch.as_tensor(gemms[0][0]))
        lin.bias.copy_(torch.as_tensor(gemms[0][1]))
        for t, a in zip((hbn.weight, hbn.bias, hbn.running_mean, hbn.running_var), bn):
            t.copy_(torch.as_tensor(a))
        out.weight.copy_(torch.as_tensor(gemms[1][0]))
        out.bias.copy_(torch.as_tensor(gemms[1][1]))
        net.eval()
        xc = torch.as_tensor(x_calib)
        ref = net(xc).numpy()  # batch norms the identity: the file's network
        for k, (_, norm) in enumerate(layers):
            a = acts[k]
            mu, sd = a.mean(dim=(0, 2)), a.std(dim=(0, 2)).clamp_min(1e-4)
            norm.weight.copy_(sd)
            norm.bias.copy_(mu)
            norm.running_mean.copy_(mu)
            norm.running_var.copy_(sd * sd)
        diff = float(np.abs(net(xc).numpy() - ref).max())
    for h in hooks:
        h.remove()
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    ref_file = sess.run(None, {sess.get_inputs()[0].name: x_calib})[0]
    return max(diff, float(np.abs(ref - ref_file).max()))


def cpu_supports_bf16(torch) -> bool:
    """True where oneDNN runs bfloat16 natively (AMX / AVX512-BF16); elsewhere bf16 is emulated and slow."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def mirror_joints(j):
    """Left/right mirror (y -> -y, left and right joints swapped) of joints (B, 24, 3), numpy."""
    return j[:, SMPL_MIRROR] * np.array([1.0, -1.0, 1.0], np.float32)


def mpjpe_mm(pred, gt, root_relative=True):
    if root_relative:
        pred = pred - pred[:, :1]
        gt = gt - gt[:, :1]
    return 1000.0 * np.linalg.norm(pred - gt, axis=-1).mean(axis=1)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--train-scenes", type=int, default=16000)
    ap.add_argument("--test-scenes", type=int, default=1500)
    ap.add_argument("--num-points", type=int, default=96, help="points per person the model takes")
    ap.add_argument("--store-points", type=int, default=128,
                    help="farthest-point samples kept in the data (>= --num-points; FPS prefixes are FPS sets)")
    ap.add_argument("--arm-mix", type=float, default=0.4,
                    help="probability that a walk/stand/crouch/step pose gets independently drawn arms")
    ap.add_argument("--rosette-mix", type=float, default=0.0,
                    help="fraction of scenes scanned by a solid-state rosette with drawn parameters "
                         "(lidar_scan_sim.random_rosette_config) instead of a spinning LiDAR")
    ap.add_argument("--sparse-mix", type=float, default=0.0,
                    help="fraction of scenes whose people stand or gesture 12-25 m out (few points)")
    ap.add_argument("--data-only", action="store_true", help="generate the --cache file and stop")
    ap.add_argument("--minutes", type=float, default=15.0, help="training wall-time budget (data generation excluded)")
    ap.add_argument("--max-epochs", type=int, default=24)
    ap.add_argument("--time-schedule", action="store_true",
                    help="cosine learning rate over --minutes instead of --max-epochs (not reproducible)")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--precision", choices=("auto", "bf16", "fp32"), default="auto",
                    help="training matmul precision: bf16 autocast (about 2.2x faster on CPUs with AMX or "
                         "AVX512-BF16; weights, loss and the output layer stay float32) or fp32; auto picks "
                         "bf16 where the CPU supports it. Evaluation and the exported model are float32.")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "freecap_core/models/lidar_pose_v4.onnx"))
    ap.add_argument("--cache", default=None, help="npz to keep the generated data in (reused when it exists)")
    ap.add_argument("--auto-epochs", action="store_true",
                    help="after 60 steps, cut --max-epochs to what fits in --minutes (the cosine schedule follows)")
    ap.add_argument("--checkpoint", default=None, help="save the weights here after every epoch")
    ap.add_argument("--init", default=None,
                    help="start from these weights (a --checkpoint of an earlier run: a warm restart of the "
                         "cosine schedule; its training record is kept under 'previous' in the sidecar)")
    ap.add_argument("--init-onnx", default=None,
                    help="start from an exported model's weights (init_from_onnx: e.g. the committed v4 file), "
                         "a fine-tune with a fresh cosine schedule")
    ap.add_argument("--export-only", action="store_true",
                    help="load --checkpoint, evaluate and export (no training; keeps the sidecar's training record)")
    args = ap.parse_args(argv)

    import torch
    from torch import nn

    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    bf16 = args.precision == "bf16" or (args.precision == "auto" and cpu_supports_bf16(torch))
    print(f"training precision: {'bf16 autocast' if bf16 else 'fp32'}", file=sys.stderr, flush=True)
    t0 = time.time()
    # train seeds: [seed * 10^7, ...); test seeds: a disjoint block far away
    cache = Path(args.cache) if args.cache else None
    if cache is not None and cache.is_file():
        z = np.load(cache)
        Xtr, Ytr, btr, rtr, Xte, Yte, bte, rte = (z[k] for k in ("Xtr", "Ytr", "btr", "rtr", "Xte", "Yte", "bte", "rte"))
        t_data = float(z["data_s"]) if "data_s" in z.files else time.time() - t0
    else:
        mix = dict(rosette_p=args.rosette_mix, sparse_p=args.sparse_mix)
        Xtr, Ytr, btr, rtr, Ttr = build_dataset(args.seed * 10_000_000, args.train_scenes, args.store_points,
                                                args.workers, args.arm_mix, **mix)
        print(f"train data: {len(Xtr)} persons in {time.time() - t0:.0f} s", file=sys.stderr, flush=True)
        Xte, Yte, bte, rte, Tte = build_dataset(args.seed * 10_000_000 + 5_000_000, args.test_scenes,
                                                args.store_points, args.workers, args.arm_mix, **mix)
        t_data = time.time() - t0
        if cache is not None:  # with the body poses: train_lidar_body_pose.py --cache reads the same file
            np.savez(cache, Xtr=Xtr, Ytr=Ytr, btr=btr, rtr=rtr, Ttr=Ttr, Xte=Xte, Yte=Yte, bte=bte, rte=rte,
                     Tte=Tte, data_s=np.array(t_data))
    print(f"data: {len(Xtr)} train / {len(Xte)} test persons in {t_data:.0f} s", file=sys.stderr, flush=True)
    if args.data_only:
        return 0
    if Xtr.shape[1] < args.num_points:
        print(f"the data holds {Xtr.shape[1]} points per person, fewer than --num-points {args.num_points}",
              file=sys.stderr)
        return 2
    Xtr, Xte = np.ascontiguousarray(Xtr[:, :args.num_points]), np.ascontiguousarray(Xte[:, :args.num_points])

    net = build_net(torch, nn)
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)
    steps_per_epoch = int(np.ceil(len(Xtr) / args.batch))
    rng = np.random.default_rng(args.seed)
    mirror = torch.as_tensor(SMPL_MIRROR)
    Xt, Yt = torch.as_tensor(Xtr), torch.as_tensor(Ytr)
    budget = args.minutes * 60.0
    max_epochs = args.max_epochs
    t_train = time.time()
    epoch = 0
    history, val_history = [], []
    ckpt = Path(args.checkpoint) if args.checkpoint else None

    def predict(x, mirror_average=False):
        net.eval()
        with torch.no_grad():
            out = np.concatenate([net(torch.as_tensor(x[i:i + 1024])).numpy() for i in range(0, len(x), 1024)])
            if mirror_average:
                xm = x * np.array([1.0, -1.0, 1.0], np.float32)
                om = mirror_joints(np.concatenate([net(torch.as_tensor(xm[i:i + 1024])).numpy()
                                                   for i in range(0, len(xm), 1024)]))
                disagree = np.sum(body_facing_xy(out) * body_facing_xy(om), axis=-1) < 0
                om[disagree] = front_back_flip(om[disagree])
                out = 0.5 * (out + om)
        return out

    old_training = {}
    previous = None
    if args.init_onnx:
        diff = init_from_onnx(torch, net, args.init_onnx, Xtr[:2048])
        print(f"started from {args.init_onnx}: joints within {diff * 1000:.3f} mm of the file's", file=sys.stderr,
              flush=True)
        prev_meta = Path(args.init_onnx).with_suffix(".json")
        previous = {"init_onnx": Path(args.init_onnx).name,
                    **({"training": json.loads(prev_meta.read_text()).get("training")} if prev_meta.is_file() else {})}
        val_history.append(float(mpjpe_mm(predict(Xte[:1500]), Yte[:1500], root_relative=False).mean()))
        print(f"epoch 0 (the start): held-out {val_history[-1]:.1f} mm/joint", file=sys.stderr, flush=True)
    if args.init:
        net.load_state_dict(torch.load(args.init))
        prev_meta = Path(args.init).with_suffix(".json")
        previous = json.loads(prev_meta.read_text()).get("training") if prev_meta.is_file() else str(args.init)
    if args.export_only:
        net.load_state_dict(torch.load(ckpt))
        meta_old = json.loads(Path(args.out).with_suffix(".json").read_text()) if Path(args.out).with_suffix(
            ".json").is_file() else {}
        old_training = meta_old.get("training", {})
        history = old_training.get("train_mm_per_joint_by_epoch", [])
        val_history = old_training.get("val_mm_per_joint_by_epoch", [])
        epoch = old_training.get("epochs", 0)
        max_epochs = old_training.get("max_epochs", max_epochs)
    while not args.export_only and epoch < max_epochs:
        net.train()
        perm = torch.as_tensor(rng.permutation(len(Xtr)))
        losses = []
        for s in range(steps_per_epoch):
            if args.auto_epochs and epoch == 0 and s == 60:
                per_epoch = (time.time() - t_train) / 60 * steps_per_epoch
                max_epochs = int(max(2, min(args.max_epochs, np.floor(0.96 * budget / per_epoch))))
                print(f"~{per_epoch:.0f} s per epoch: {max_epochs} epochs in the {args.minutes} min budget",
                      file=sys.stderr, flush=True)
            # cosine schedule over max_epochs (deterministic); the time budget only truncates it
            frac = min((epoch * steps_per_epoch + s) / (max_epochs * steps_per_epoch), 1.0)
            if args.time_schedule:  # the committed v1 model: cosine over the wall-time budget
                frac = min((time.time() - t_train) / budget, 1.0)
            for gp in opt.param_groups:
                gp["lr"] = args.lr * 0.5 * (1 + np.cos(np.pi * frac)) + 1e-5
            idx = perm[s * args.batch:(s + 1) * args.batch]
            if len(idx) < 2:
                continue
            x, y = Xt[idx].clone(), Yt[idx].clone()
            flip = torch.rand(len(idx)) < 0.5
            x[flip, :, 1] *= -1
            y[flip] = y[flip][:, mirror]
            y[flip, :, 1] *= -1
            x = x + 0.005 * torch.randn_like(x)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                pred = net(x)
            loss = torch.linalg.norm(pred.float() - y, dim=-1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
        epoch += 1
        history.append(float(np.mean(losses)) * 1000)
        val_history.append(float(mpjpe_mm(predict(Xte[:1500]), Yte[:1500], root_relative=False).mean()))
        print(f"epoch {epoch}/{max_epochs}: train {history[-1]:.1f} mm/joint, held-out {val_history[-1]:.1f}, "
              f"{time.time() - t_train:.0f} s", file=sys.stderr, flush=True)
        if ckpt is not None:
            torch.save(net.state_dict(), ckpt)
        if time.time() - t_train > budget:
            break
    t_fit = time.time() - t_train

    figures = {}
    for tta in (False, True):
        pte = predict(Xte, mirror_average=tta)
        err = mpjpe_mm(pte, Yte)
        err_abs = mpjpe_mm(pte, Yte, root_relative=False)
        wrong = mpjpe_mm(pte, front_back_flip(Yte)) < err
        fig = {"test_persons": int(len(Xte)), "mpjpe_mm": float(err.mean()), "abs_mpjpe_mm": float(err_abs.mean()),
               "facing_wrong": float(wrong.mean()), "by_beams": {}, "by_range_32_beams": {}}
        for b in (*BEAMS, ROSETTE):
            m = bte == b
            if m.any():
                fig["by_beams"]["rosette" if b == ROSETTE else str(b)] = {"persons": int(m.sum()),
                                                                          "mpjpe_mm": float(err[m].mean()),
                                                                          "facing_wrong": float(wrong[m].mean())}
        for lo, hi in ((0, 5), (5, 10), (10, 15), (15, 20), (0, 15)):
            m = (bte == 32) & (rte >= lo) & (rte < hi)
            if m.any():
                fig["by_range_32_beams"][f"{lo}-{hi}m"] = {"persons": int(m.sum()), "mpjpe_mm": float(err[m].mean())}
        figures["mirror_average" if tta else "direct"] = fig
    use_tta = figures["mirror_average"]["mpjpe_mm"] < figures["direct"]["mpjpe_mm"]
    figures = {**figures["mirror_average" if use_tta else "direct"],
               "other": {"mirror_average" if not use_tta else "direct":
                         figures["mirror_average" if not use_tta else "direct"]}}
    print(json.dumps(figures, indent=1), file=sys.stderr)

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    dummy = torch.zeros(4, args.num_points, 3)
    torch.onnx.export(net, (dummy,), str(out), input_names=["points"], output_names=["joints"],
                      dynamic_axes={"points": {0: "batch"}, "joints": {0: "batch"}}, opset_version=17, dynamo=False)
    meta = {
        "contract": "points (B, N, 3) float32 normalised (freecap_core.lidar_people.normalise_points) -> "
                    "joints (B, 24, 3) float32 SMPL-24 metres in the same frame",
        "input_name": "points", "joints_output": "joints", "num_points": args.num_points,
        "normalisation": "centroid_sensor_yaw", "ground_threshold_m": GROUND_THRESHOLD_M,
        "network": describe_net(),
        "test_time_mirror": bool(use_tta),
        "parameters": int(sum(p.numel() for p in net.parameters())),
        "training": {"seed": args.seed, "train_scenes": args.train_scenes, "train_persons": int(len(Xtr)),
                     "test_scenes": args.test_scenes, "rosette_mix": args.rosette_mix,
                     "sparse_mix": args.sparse_mix, "epochs": epoch, "batch": args.batch, "lr": args.lr,
                     "minutes_budget": args.minutes, "max_epochs": max_epochs,
                     "epochs_chosen_by_time": bool(args.auto_epochs), "arm_mix": args.arm_mix,
                     "time_truncated": epoch < max_epochs, "fit_s": round(t_fit, 1), "data_s": round(t_data, 1),
                     "threads": args.threads, "precision": "bf16" if bf16 else "fp32",
                     "train_mm_per_joint_by_epoch": [round(h, 1) for h in history],
                     "val_mm_per_joint_by_epoch": [round(h, 1) for h in val_history],
                     "val_first_is_start": bool(args.init_onnx),
                     "data": "freecap_core.lidar_scan_sim scan simulator (sphere-swept SMPL bodies; spinning and, "
                             "with rosette_mix, drawn solid-state rosette scanners), seeds "
                             f"{args.seed * 10_000_000}+k train, {args.seed * 10_000_000 + 5_000_000}+k test",
                     "torch": torch.__version__},
        "test_figures": figures,
    }
    meta["training"]["command"] = "python training/train_lidar_pose.py " + " ".join(argv if argv is not None
                                                                                  else sys.argv[1:])
    if previous is not None:
        meta["training"]["previous"] = previous
    if args.export_only and old_training:
        meta["training"] = old_training
    meta["training"].setdefault("total_s", round(time.time() - t0, 1))
    out.with_suffix(".json").write_text(json.dumps(meta, indent=1) + "\n")
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB); {time.time() - t0:.0f} s from start "
          "(data, training, evaluation and export)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
