"""``freecap models``: the published 2D pose ONNX models, and tiny generated stand-ins.

- ``freecap models list`` — the catalogue (name, role, input size, URL, pinned checksum).
- ``freecap models download [--dir DIR] [NAME ...]`` — fetches the published RTMPose / RTMDet /
  YOLOX ONNX archives (OpenMMLab's ``onnx_sdk`` zips holding ``end2end.onnx``), checks their
  SHA-256, and writes ``DIR/<name>.onnx`` atomically. Without network it fails with a clear
  message; nothing else in FreeCap depends on it (model paths are plain configuration).
- ``freecap models speed`` — ms per 1080p frame of the shipped MoveNet (the default 2D model) against
  the people in the frame (copies of a real person, ``services/offline/data/person_crop.jpg``).
- ``freecap models overhead`` — per-frame cost of the 2D pipeline *outside* the models (letter-box
  and normalise, box decoding + NMS, affine crops, SimCC decoding, 2D tracking) measured with
  generated models of the real input/output signatures whose own compute is negligible.

Checksums: OpenMMLab publishes no SHA-256 for these archives. An entry whose ``sha256`` is
``None`` is verified trust-on-first-use: the first download records its digest in
``DIR/SHA256SUMS`` (and prints it); every later download must match it. ``--sha256 NAME=HEX``
pins a digest you obtained elsewhere.

``overhead`` uses the generated stand-in models of :mod:`services.offline.stand_in_models`.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import sys
import tempfile
import time
import urllib.error
import urllib.request
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

_SDK = "https://download.openmmlab.com/mmpose/v1/projects/rtmposev1/onnx_sdk/"


@dataclass(frozen=True)
class PublishedModel:
    """One published ONNX model: role "detector" or "pose"; input_size (width, height) px."""

    name: str
    role: str
    url: str
    input_size: tuple[int, int]
    sha256: str | None
    note: str


CATALOGUE: tuple[PublishedModel, ...] = (
    PublishedModel("rtmpose-m", "pose", _SDK + "rtmpose-m_simcc-body7_pt-body7_420e-256x192-e48f03d0_20230504.zip",
                   (192, 256), None, "RTMPose-m body7, COCO-17, SimCC split 2.0 (default pose model)"),
    PublishedModel("rtmpose-l", "pose", _SDK + "rtmpose-l_simcc-body7_pt-body7_420e-256x192-4dba18fc_20230504.zip",
                   (192, 256), None, "RTMPose-l body7, COCO-17 (more accurate, ~2x slower)"),
    PublishedModel("yolox-m", "detector", _SDK + "yolox_m_8xb8-300e_humanart-c2c7a14a.zip",
                   (640, 640), None, "YOLOX-m person detector (Human-Art), end2end with NMS; raw pixels (no mean/std)"),
    PublishedModel("rtmdet-nano", "detector", _SDK + "rtmdet_nano_8xb32-100e_coco-obj365-person-05d8511e.zip",
                   (320, 320), None, "RTMDet-nano person detector, end2end with NMS (fast)"),
)


def _by_name() -> dict[str, PublishedModel]:
    return {m.name: m for m in CATALOGUE}


# --------------------------------------------------------------------------- download
def _fetch(url: str, timeout: float) -> bytes:
    try:
        with urllib.request.urlopen(url, timeout=timeout) as resp:  # noqa: S310 (fixed https URLs)
            return resp.read()
    except (urllib.error.URLError, TimeoutError, OSError) as exc:
        reason = getattr(exc, "reason", exc)
        raise RuntimeError(
            f"cannot download {url}: {reason}. This machine seems to have no internet access; download the file "
            "on a machine that has, unzip it, and put its end2end.onnx where the configuration's model path points"
        ) from None


def _extract_onnx(name: str, blob: bytes) -> bytes:
    if blob[:2] != b"PK":
        return blob  # a bare .onnx file
    with zipfile.ZipFile(io.BytesIO(blob)) as zf:
        onnx_names = [n for n in zf.namelist() if n.endswith(".onnx")]
        if not onnx_names:
            raise RuntimeError(f"{name}: the archive holds no .onnx file ({zf.namelist()[:5]} ...)")
        return zf.read(sorted(onnx_names, key=lambda n: (not n.endswith("end2end.onnx"), n))[0])


def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _read_sums(path: Path) -> dict[str, str]:
    if not path.exists():
        return {}
    out = {}
    for line in path.read_text().splitlines():
        parts = line.split()
        if len(parts) == 2:
            out[parts[1]] = parts[0]
    return out


def download(names: list[str], directory: Path, *, pins: dict[str, str] | None = None, timeout: float = 60.0) -> list[dict]:
    """Fetch, verify and store models; returns one row per model (name, path, sha256, verified)."""
    cat = _by_name()
    unknown = [n for n in names if n not in cat]
    if unknown:
        raise RuntimeError(f"unknown model(s) {unknown}; known: {sorted(cat)} (see `freecap models list`)")
    sums_path = directory / "SHA256SUMS"
    sums = _read_sums(sums_path)
    rows = []
    for n in names:
        m = cat[n]
        print(f"downloading {n} from {m.url}", file=sys.stderr)
        blob = _fetch(m.url, timeout)
        digest = hashlib.sha256(blob).hexdigest()
        expected = (pins or {}).get(n) or m.sha256 or sums.get(Path(m.url).name)
        if expected is not None and digest != expected.lower():
            raise RuntimeError(f"{n}: SHA-256 {digest} does not match the expected {expected}; the download is "
                               "corrupt or the published file changed — nothing was written")
        onnx_bytes = _extract_onnx(n, blob)
        out = directory / f"{n}.onnx"
        _atomic_write(out, onnx_bytes)
        if expected is None:
            sums[Path(m.url).name] = digest
            print(f"{n}: no published checksum; recorded sha256 {digest} in {sums_path} (trust on first use)",
                  file=sys.stderr)
        rows.append({"name": n, "path": str(out), "sha256": digest, "verified": expected is not None})
    _atomic_write(sums_path, "".join(f"{v}  {k}\n" for k, v in sorted(sums.items())).encode())
    return rows


# --------------------------------------------------------------------------- overhead
def measure_overhead(*, frames: int = 50, persons: int = 4, image_wh=(1280, 720), threads: int = 1, seed: int = 0) -> dict:
    """Per-frame pipeline cost outside the model runs, ms (median over ``frames``).

    Builds real-signature models (detector 640x640 end2end, RTMPose 192x256, SimCC split 2) whose
    compute is a few reductions, renders ``persons`` coloured boxes into a ``image_wh`` BGR frame
    (JPEG-encoded, so JPEG decoding is part of the cost as for phones/streams), and times: JPEG
    decode, detector pre/post (letter-box, normalise, NMS), crop (affine warps, normalise), SimCC
    decode and the 2D tracker when ``freecap_core.tracking2d`` is present.
    """
    import cv2

    from freecap_core.pose2d import DetectorConfig, Pose2DConfig, PoseModelConfig, TopDownPose

    from ..offline.stand_in_models import make_blob_pose_onnx, make_box_detector_onnx

    rng = np.random.default_rng(seed)
    w, h = image_wh
    with tempfile.TemporaryDirectory() as d:
        det_p, pose_p = Path(d) / "det.onnx", Path(d) / "pose.onnx"
        make_box_detector_onnx(det_p, input_wh=(640, 640))
        make_blob_pose_onnx(pose_p, input_wh=(192, 256))
        cfg = Pose2DConfig(
            DetectorConfig(str(det_p), mean=(100, 100, 100), std=(100, 100, 100)),
            PoseModelConfig(str(pose_p)),
            intra_op_threads=threads,
        )
        pipe = TopDownPose(cfg)
        try:
            from freecap_core.tracking2d import Tracker2D, Tracker2DConfig  # type: ignore[import-not-found]

            tracker = Tracker2D(Tracker2DConfig())
        except ImportError:
            tracker = None
        rows = {k: [] for k in ("jpeg_decode", "detector_pre", "detector_post", "crop", "decode", "track",
                                "detector_run", "pose_run")}
        for i in range(frames):
            img = np.zeros((h, w, 3), np.uint8)
            for p in range(min(persons, 3)):
                x0 = int(rng.integers(0, w - 200))
                y0 = int(rng.integers(0, h - 400))
                img[y0:y0 + 380, x0:x0 + 160, p] = 230
            ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])
            t0 = time.perf_counter()
            frame = cv2.imdecode(jpg, cv2.IMREAD_COLOR)
            t1 = time.perf_counter()
            tm: dict = {}
            boxes, _ = pipe.detect(frame, tm)
            # the generated detector finds one box per colour channel; top up to `persons` crops
            extra = np.tile(boxes[:1], (max(0, persons - len(boxes)), 1)) if len(boxes) else np.zeros((0, 4))
            boxes = np.concatenate([boxes, extra])
            kp, sc = pipe.estimate(frame, boxes, tm)
            t2 = time.perf_counter()
            if tracker is not None:
                tracker.update(kp, sc, i / 30.0)
            t3 = time.perf_counter()
            rows["jpeg_decode"].append(1e3 * (t1 - t0))
            rows["track"].append(1e3 * (t3 - t2))
            for k in ("detector_pre", "detector_post", "crop", "decode", "detector_run", "pose_run"):
                rows[k].append(tm.get(k, 0.0))
    med = {k: float(np.median(v)) for k, v in rows.items()}
    med["overhead_total"] = sum(med[k] for k in ("jpeg_decode", "detector_pre", "detector_post", "crop", "decode", "track"))
    med["tracker"] = tracker is not None
    return med


# --------------------------------------------------------------------------- shipped model speed
PERSON_CROP = Path(__file__).resolve().parents[1] / "offline" / "data" / "person_crop.jpg"


def crowd_frame(people: int, image_wh=(1920, 1080), person_h: int = 480) -> np.ndarray:
    """A ``image_wh`` BGR frame with ``people`` copies of a real person (``offline/data/person_crop.jpg``,
    scaled to ``person_h`` px) on a grey background, in rows of up to 6."""
    import cv2

    w, h = image_wh
    crop = cv2.imread(str(PERSON_CROP))
    crop = cv2.resize(crop, (int(round(crop.shape[1] * person_h / crop.shape[0])), person_h), interpolation=cv2.INTER_AREA)
    frame = np.full((h, w, 3), 190, np.uint8)
    cols = max(1, min(people, 6))
    rows = max(1, -(-people // 6))
    ph, pw = min(person_h, h // rows - 10), min(crop.shape[1], w // cols - 10)
    for i in range(people):
        r, c = divmod(i, 6)
        y, x = 5 + r * (h // rows), 5 + c * (w // cols)
        frame[y:y + ph, x:x + pw] = crop[:ph, :pw]
    return frame


def measure_speed(people_counts=(0, 1, 2, 4, 6, 10), *, frames: int = 20, refine: str | None = "movenet-lightning",
                  long_side: int = 256, threads: int = 1) -> list[dict]:
    """ms per 1920x1080 frame of the shipped MoveNet pipeline (one onnxruntime thread by default) against
    the people in the frame, as one camera stream (its :class:`~freecap_core.movenet.TileSchedule`: tiles run
    on some frames only, so the per-frame cost is the mean over ``frames``): rows {people, found, tiles (tile
    passes per frame, mean), ms_median, ms_p90 (wall), cpu_ms (mean CPU time of this process per frame: the
    cost on one core, what a machine shared with other jobs still measures well), cpu_ms_max (the frame with
    the most work), multipose_ms, refine_ms (wall, mean)}."""
    from freecap_core.movenet import MoveNetConfig, MoveNetPose

    pose = MoveNetPose(MoveNetConfig(refine=refine, long_side=long_side, intra_op_threads=threads))
    rows = []
    for n in people_counts:
        img = crowd_frame(n)
        pose.process(img)  # warm-up
        schedule = pose.tile_schedule()  # a new camera stream: its first full frame tiles
        ms, cpu, det, ref, found, tiles = [], [], [], [], [], []
        for _ in range(frames):
            t0, c0 = time.perf_counter(), time.process_time()
            r = pose.process(img, schedule)
            ms.append(1e3 * (time.perf_counter() - t0))
            cpu.append(1e3 * (time.process_time() - c0))
            det.append(r.timings_ms.get("detector_run", 0.0))
            ref.append(r.timings_ms.get("pose_run", 0.0))
            found.append(r.num_detections)
            tiles.append(r.timings_ms.get("tiles", 0))
        rows.append({"people": n, "found": int(np.median(found)), "tiles": round(float(np.mean(tiles)), 2),
                     "ms_median": round(float(np.median(ms)), 1), "ms_p90": round(float(np.percentile(ms, 90)), 1),
                     "cpu_ms": round(float(np.mean(cpu)), 1), "cpu_ms_max": round(float(np.max(cpu)), 1),
                     "multipose_ms": round(float(np.mean(det)), 1), "refine_ms": round(float(np.mean(ref)), 1)})
    return rows


def _cmd_speed(args) -> int:
    counts = tuple(int(v) for v in args.people.split(","))
    rows = measure_speed(counts, frames=args.frames, refine=None if args.refine == "none" else f"movenet-{args.refine}",
                         long_side=args.long_side, threads=args.threads)
    if args.json:
        print(json.dumps({"rows": rows}))
        return 0
    print(f"shipped MoveNet multipose {args.long_side} px + {args.refine}, 1920x1080 frames, {args.threads} thread(s)")
    print(f"{'people':>6s} {'found':>5s} {'tiles':>5s} {'cpu ms':>7s} {'cpu max':>7s} {'wall ms':>8s} {'p90':>6s} "
          f"{'multipose':>9s} {'refine':>7s}")
    for r in rows:
        print(f"{r['people']:6d} {r['found']:5d} {r['tiles']:5.2f} {r['cpu_ms']:7.1f} {r['cpu_ms_max']:7.1f} "
              f"{r['ms_median']:8.1f} {r['ms_p90']:6.1f} {r['multipose_ms']:9.1f} {r['refine_ms']:7.1f}")
    return 0


# --------------------------------------------------------------------------- CLI
def _cmd_list(args) -> int:
    rows = [{"name": m.name, "role": m.role, "input_size": list(m.input_size), "url": m.url,
             "sha256": m.sha256, "note": m.note} for m in CATALOGUE]
    if args.json:
        print(json.dumps({"rows": rows}))
        return 0
    for r in rows:
        print(f"{r['name']:<12} {r['role']:<9} {r['input_size'][0]}x{r['input_size'][1]:<5} {r['note']}")
        print(f"{'':<12} {r['url']}  sha256: {r['sha256'] or 'not published (recorded on first download)'}")
    return 0


def _cmd_download(args) -> int:
    pins = {}
    for item in args.sha256 or []:
        name, _, hexd = item.partition("=")
        if not hexd or len(hexd) != 64:
            print(f"freecap models download: --sha256 expects NAME=<64 hex digits>, got {item!r}", file=sys.stderr)
            return 2
        pins[name] = hexd.lower()
    names = args.names or ["rtmpose-m", "rtmdet-nano"]
    try:
        rows = download(names, Path(args.dir), pins=pins, timeout=args.timeout)
    except RuntimeError as exc:
        print(f"freecap models download: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps({"rows": rows}))
    else:
        for r in rows:
            print(f"{r['name']}: {r['path']} sha256 {r['sha256']}{'' if r['verified'] else ' (recorded)'}")
    return 0


def _cmd_overhead(args) -> int:
    print(f"measuring {args.frames} frames, {args.persons} persons, {args.width}x{args.height} ...", file=sys.stderr)
    med = measure_overhead(frames=args.frames, persons=args.persons, image_wh=(args.width, args.height),
                           threads=args.threads)
    if args.json:
        print(json.dumps({"rows": [med]}))
        return 0
    for k, v in med.items():
        print(f"{k:<16} {v:8.2f} ms" if isinstance(v, float) else f"{k:<16} {v}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("models", help="list / download the published 2D pose ONNX models; measure pipeline overhead")
    msub = p.add_subparsers(dest="models_command", metavar="ACTION")
    pl = msub.add_parser("list", help="the catalogue of published models")
    pl.add_argument("--json", action="store_true")
    pl.set_defaults(func=_cmd_list)
    pd = msub.add_parser("download", help="fetch ONNX models (needs internet), verify SHA-256, store as DIR/NAME.onnx")
    pd.add_argument("names", nargs="*", help="models to fetch (default: rtmpose-m rtmdet-nano)")
    pd.add_argument("--dir", default=os.path.join("~", ".cache", "freecap", "models").replace("~", str(Path.home())))
    pd.add_argument("--sha256", action="append", metavar="NAME=HEX", help="pin a digest")
    pd.add_argument("--timeout", type=float, default=60.0, help="network timeout, s")
    pd.add_argument("--json", action="store_true")
    pd.set_defaults(func=_cmd_download)
    ps = msub.add_parser("speed", help="ms per 1080p frame of the shipped MoveNet against the people in it")
    ps.add_argument("--people", default="0,1,2,4,6,10", help="comma-separated people counts")
    ps.add_argument("--frames", type=int, default=30)
    ps.add_argument("--refine", default="lightning", choices=("lightning", "thunder", "none"))
    ps.add_argument("--long-side", type=int, default=256)
    ps.add_argument("--threads", type=int, default=1)
    ps.add_argument("--json", action="store_true")
    ps.set_defaults(func=_cmd_speed)
    po = msub.add_parser("overhead", help="per-frame ms of the 2D pipeline outside the models")
    po.add_argument("--frames", type=int, default=50)
    po.add_argument("--persons", type=int, default=4)
    po.add_argument("--width", type=int, default=1280)
    po.add_argument("--height", type=int, default=720)
    po.add_argument("--threads", type=int, default=1)
    po.add_argument("--json", action="store_true")
    po.set_defaults(func=_cmd_overhead)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


__all__ = ["CATALOGUE", "PublishedModel", "crowd_frame", "download", "measure_overhead", "measure_speed", "register"]
