"""The torch side of ``train_lidar_body_pose.py``: v4's frozen network read from ONNX, the body-pose
head, its training and the export of the combined v5 model (dev-only: needs PyTorch and onnx)."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from freecap_core.skeleton import NUM_JOINTS

ROOT = Path(__file__).resolve().parents[1]


def onnx_weights(path):
    """The v4 graph's weights in order: 4 convs (W, b), head Gemm (W, b), BN (g, b, mean, var), out Gemm (W, b)."""
    import onnx
    from onnx import numpy_helper

    m = onnx.load(str(path))
    init = {i.name: numpy_helper.to_array(i) for i in m.graph.initializer}
    convs = [(init[n.input[1]], init[n.input[2]]) for n in m.graph.node if n.op_type == "Conv"]
    gemms = [(init[n.input[1]], init[n.input[2]]) for n in m.graph.node if n.op_type == "Gemm"]
    bns = [tuple(init[k] for k in n.input[1:5]) for n in m.graph.node if n.op_type == "BatchNormalization"]
    if len(convs) != 4 or len(gemms) != 2 or len(bns) != 1:
        raise SystemExit(f"{path}: not the v4 two-stage PointNet graph (convs {len(convs)}, gemms {len(gemms)})")
    return convs, gemms, bns[0]


def build_model(torch, nn, base_path, hidden=512):
    convs, gemms, bn = onnx_weights(base_path)

    class V5(nn.Module):
        """v4's network (frozen, BN folded as in its ONNX file) + the body-pose head."""

        def __init__(self):
            super().__init__()
            self.c = nn.ModuleList([nn.Conv1d(w.shape[1], w.shape[0], 1) for w, _ in convs])
            for m, (w, b) in zip(self.c, convs):
                m.weight.data = torch.as_tensor(w.copy())
                m.bias.data = torch.as_tensor(b.copy())
            self.fc = nn.Linear(gemms[0][0].shape[1], gemms[0][0].shape[0])
            self.fc.weight.data, self.fc.bias.data = (torch.as_tensor(a.copy()) for a in gemms[0])
            self.bn = nn.BatchNorm1d(len(bn[0]))
            self.bn.weight.data, self.bn.bias.data = torch.as_tensor(bn[0].copy()), torch.as_tensor(bn[1].copy())
            self.bn.running_mean.data, self.bn.running_var.data = (torch.as_tensor(a.copy()) for a in bn[2:])
            self.out = nn.Linear(gemms[1][0].shape[1], gemms[1][0].shape[0])
            self.out.weight.data, self.out.bias.data = (torch.as_tensor(a.copy()) for a in gemms[1])
            for p in self.parameters():
                p.requires_grad_(False)
            nf = self.fc.in_features + self.fc.out_features
            self.pose = nn.Sequential(nn.Linear(nf, hidden), nn.LayerNorm(hidden), nn.ReLU(),
                                      nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, NUM_JOINTS * 7))

        def features(self, points):
            x = points.transpose(1, 2)
            loc = torch.relu(self.c[1](torch.relu(self.c[0](x))))
            g = loc.max(dim=2, keepdim=True).values
            x = torch.cat([loc, g.expand_as(loc)], dim=1)
            g2 = torch.relu(self.c[3](torch.relu(self.c[2](x)))).max(dim=2).values
            pooled = torch.cat([g2, g[:, :, 0]], dim=1)
            hid = torch.relu(self.bn(self.fc(pooled)))
            return torch.cat([pooled, hid], dim=1), hid

        def pose_head(self, feats):
            o = self.pose(feats).view(-1, NUM_JOINTS, 7)
            rot6d = o[..., :6] + torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])  # identity at zero
            sigma = torch.nn.functional.softplus(o[..., 6]) + 0.01
            return rot6d, sigma

        def forward(self, points):
            feats, hid = self.features(points)
            joints = self.out(hid).view(-1, NUM_JOINTS, 3)
            rot6d, sigma = self.pose_head(feats)
            return joints, rot6d, sigma

    return V5()


def rot6d_to_matrix_torch(torch, r6):
    """(..., 6) -> (..., 3, 3): columns a1, a2 Gram-Schmidt orthonormalised, third their cross product."""
    a1, a2 = r6[..., 0:3], r6[..., 3:6]
    b1 = a1 / a1.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    a2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = a2 / a2.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def geodesic_rad_np(Ra, Rb):
    tr = np.einsum("...ij,...ij->...", Ra, Rb)
    return np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))


def train_and_export(args, d, t0, argv):
    import torch
    from torch import nn
    from train_lidar_body_pose import mirror_rotations, rotvec_to_matrix_np

    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    net = build_model(torch, nn, args.base, hidden=args.hidden)
    net.eval()
    Xtr, Xte = d["Xtr"][:, :96].astype(np.float32), d["Xte"][:, :96].astype(np.float32)
    Rtr = rotvec_to_matrix_np(d["Ttr"].astype(np.float64)).astype(np.float32)
    Rte = rotvec_to_matrix_np(d["Tte"].astype(np.float64)).astype(np.float32)
    flip = np.array([1.0, -1.0, 1.0], np.float32)

    def feats(x):
        with torch.no_grad():
            return torch.cat([net.features(torch.as_tensor(x[i:i + 2048]))[0] for i in range(0, len(x), 2048)])

    tf = time.time()
    fcache = Path(args.features_cache) if args.features_cache else None
    if fcache is not None and fcache.is_file():
        z = np.load(fcache)
        Ftr, Fte, t_feat = torch.as_tensor(z["Ftr"]), torch.as_tensor(z["Fte"]), float(z["t_feat"])
    else:
        Ftr = torch.cat([feats(Xtr), feats(Xtr * flip)])
        Fte = feats(Xte)
        t_feat = time.time() - tf
        if fcache is not None:
            np.savez(fcache, Ftr=Ftr.numpy(), Fte=Fte.numpy(), t_feat=np.array(t_feat))
    Gtr = torch.as_tensor(np.concatenate([Rtr, mirror_rotations(Rtr.astype(np.float64)).astype(np.float32)]))
    print(f"features: {len(Ftr)} train rows in {t_feat:.0f} s", file=sys.stderr, flush=True)
    opt = torch.optim.AdamW(net.pose.parameters(), lr=args.lr, weight_decay=1e-4)
    rng = np.random.default_rng(args.seed)
    steps = int(np.ceil(len(Ftr) / args.batch))
    history, val_history = [], []
    t_train = time.time()

    def predict_R(F):
        net.pose.eval()
        with torch.no_grad():
            r6, sig = net.pose_head(F)
            return rot6d_to_matrix_torch(torch, r6).numpy(), sig.numpy()

    for epoch in range(args.epochs):
        net.pose.train()
        perm = torch.as_tensor(rng.permutation(len(Ftr)))
        losses = []
        for s in range(steps):
            frac = (epoch * steps + s) / (args.epochs * steps)
            for gp in opt.param_groups:
                gp["lr"] = args.lr * 0.5 * (1 + np.cos(np.pi * frac)) + 1e-5
            idx = perm[s * args.batch:(s + 1) * args.batch]
            if len(idx) < 2:
                continue
            r6, sig = net.pose_head(Ftr[idx])
            R = rot6d_to_matrix_torch(torch, r6)
            G = Gtr[idx]
            fro = (R - G).flatten(-2).norm(dim=-1)
            with torch.no_grad():
                tr = (R * G).sum((-1, -2))
                ang = torch.arccos(((tr - 1) / 2).clamp(-1 + 1e-6, 1 - 1e-6))
            loss = fro.mean() + 0.1 * (ang / sig + torch.log(sig)).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(float(np.degrees(ang.mean())))
        history.append(float(np.mean(losses)))
        Rp, _ = predict_R(Fte[:3000])
        val_history.append(float(np.degrees(geodesic_rad_np(Rp, Rte[:3000]).mean())))
        print(f"epoch {epoch + 1}/{args.epochs}: train {history[-1]:.2f} deg/joint, held-out {val_history[-1]:.2f}, "
              f"{time.time() - t_train:.0f} s", file=sys.stderr, flush=True)
    t_fit = time.time() - t_train

    Rp, sig = predict_R(Fte)
    ang = np.degrees(geodesic_rad_np(Rp, Rte))  # (N, 24)
    figs = {"test_persons": int(len(Xte)), "geodesic_deg_mean": float(ang.mean()),
            "geodesic_deg_by_joint": [round(float(a), 2) for a in ang.mean(0)],
            "sigma_deg_by_joint": [round(float(a), 2) for a in np.degrees(sig).mean(0)],
            "sigma_vs_error_rank_corr": float(np.corrcoef(np.argsort(np.argsort(sig.ravel())),
                                                          np.argsort(np.argsort(ang.ravel())))[0, 1]),
            "by_beams": {}}
    for b in (16, 32, 64, 128, 0):  # 0: solid-state rosette scans (train_lidar_pose.ROSETTE)
        m = d["bte"] == b
        if m.any():
            figs["by_beams"][str(b) if b else "rosette"] = {"persons": int(m.sum()),
                                                            "geodesic_deg_mean": float(ang[m].mean())}
    print(json.dumps(figs, indent=1), file=sys.stderr)

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    base_meta_path = Path(args.base).with_suffix(".json")
    base_meta = json.loads(base_meta_path.read_text()) if base_meta_path.is_file() else {}
    num_points = int(base_meta.get("num_points", 96))

    class Export(nn.Module):
        def __init__(self, m):
            super().__init__()
            self.m = m

        def forward(self, points):
            j, r6, s = self.m(points)
            return j, r6, s

    net.eval()
    dummy = torch.zeros(4, num_points, 3)
    torch.onnx.export(Export(net), (dummy,), str(out), input_names=["points"],
                      output_names=["joints", "body_pose_6d", "body_pose_sigma"],
                      dynamic_axes={"points": {0: "batch"}, "joints": {0: "batch"}, "body_pose_6d": {0: "batch"},
                                    "body_pose_sigma": {0: "batch"}}, opset_version=17, dynamo=False)
    import onnx
    from fold_pointnet_onnx import chunk_point_axis, fold_global_features

    # the same network, cheaper to run: the global feature folded, the points in 2 chunks (a dynamic point axis)
    onnx.save(chunk_point_axis(fold_global_features(onnx.load(str(out))), 2), str(out))
    meta = {k: v for k, v in base_meta.items() if k not in ("training", "test_figures", "contract", "network",
                                                            "parameters")}
    meta.update({
        "version": args.version,
        "contract": "points (B, N, 3) float32 normalised (freecap_core.lidar_people.normalise_points) -> "
                    "joints (B, 24, 3) float32 SMPL-24 metres in the same frame; body_pose_6d (B, 24, 6) "
                    "float32: per joint the first two columns of its rotation matrix (row 0 the template's "
                    "orientation in the normalised frame, rows 1-23 local); body_pose_sigma (B, 24) float32 "
                    "radians, the expected angular error per joint",
        "joints_output": "joints", "body_pose_output": "body_pose_6d", "body_pose_format": "rot6d",
        "body_pose_sigma_output": "body_pose_sigma",
        "network": (base_meta.get("network", "v4") + f" (frozen, {Path(args.base).name}) + body-pose head: pooled features and the "
                    f"joint head's hidden layer (896) | 896-{args.hidden} LayerNorm-{args.hidden}-168 "
                    "(24 x 6-D rotation + sigma)"),
        "parameters": int(sum(p.numel() for p in net.parameters())),
        "base_model": {"file": Path(args.base).name, "training": base_meta.get("training"),
                       "test_figures": base_meta.get("test_figures")},
        "training": {"seed": args.seed, "train_scenes": args.train_scenes, "train_persons": int(len(Xtr)),
                     "test_scenes": args.test_scenes, "test_persons": int(len(Xte)), "epochs": args.epochs,
                     "batch": args.batch, "lr": args.lr, "hidden": args.hidden, "arm_mix": args.arm_mix, "threads": args.threads,
                     "rosette_mix": args.rosette_mix, "sparse_mix": args.sparse_mix,
                     "train_persons_used": args.train_persons,
                     "data_s": float(d.get("data_s", np.nan)), "features_s": round(t_feat, 1),
                     "fit_s": round(t_fit, 1), "train_deg_per_joint_by_epoch": [round(h, 2) for h in history],
                     "val_deg_per_joint_by_epoch": [round(h, 2) for h in val_history],
                     "data": "train_lidar_pose.make_scene_samples (scan simulator, posed_people's theta), seeds "
                             f"{args.seed * 10_000_000}+k train, {args.seed * 10_000_000 + 5_000_000}+k test",
                     "torch": torch.__version__,
                     "command": "python training/train_lidar_body_pose.py " + " ".join(
                         argv if argv is not None else sys.argv[1:])},
        "body_pose_test_figures": figs,
        "onnx_graph": ("the exported graph with its broadcast global feature folded out of the per-point convolution and its "
                       "point axis in 2 chunks (training/fold_pointnet_onnx.py): the same network, the answers within float32 "
                       "rounding (about 1e-6 m) of the unfolded export; any even number of points up to 96 runs (set_input)"),
        "set_input": {"multiple_of": 2},
    })
    meta["training"]["total_s"] = round(time.time() - t0 + float(d.get("data_s", 0.0)), 1)
    out.with_suffix(".json").write_text(json.dumps(meta, indent=1) + "\n")
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB)", file=sys.stderr)
    return 0
