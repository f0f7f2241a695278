"""``freecap export RECORDING_OR_RESULTS --format bvh|smpl|json|rrd -o OUT``: motion files per person.

Reads the ``results.smpl`` stream (``freecap.pose_results`` frames) of a recording directory
made by ``freecap record`` (or a ``.fcr`` stream file directly) and writes one file per
person into the directory OUT: ``person_<id>.bvh`` / ``.npz`` / ``.json``
(formats in ``docs/exports.md``). Files are written atomically (temp file, fsync, rename).
A progress bar goes to stderr; ``--json`` prints ``{"rows": [...]}`` (one row per file) on stdout.
``--format rrd`` writes one Rerun recording instead (``OUT`` ending in ``.rrd``, else ``OUT/recording.rrd``)
with the results, the LiDAR sweeps and the camera estimates of the recording (``docs/rerun.md``).
"""

from __future__ import annotations

import json
import os
import struct
import sys
from collections.abc import Iterator
from pathlib import Path

from freecap_core.errors import FreeCapError
from freecap_core.export import SUFFIX, collect_tracks, export_bytes
from freecap_core.frames import PoseResults
from services.bus import schema
from services.bus.recording import Recording
from services.progress import ProgressBar

RESULTS_STREAM = "results.smpl"
_LEN = struct.Struct("<I")


class ExportError(Exception):
    """The input cannot be exported (not a recording, no results stream)."""


def _iter_fcr(path: Path) -> Iterator[bytes]:
    with open(path, "rb") as f:
        while True:
            head = f.read(4)
            if len(head) < 4:
                return
            (n,) = _LEN.unpack(head)
            if n > schema.MAX_FRAME_BYTES:
                return
            payload = f.read(n)
            if len(payload) < n:
                return
            yield payload


def open_results(source: str | os.PathLike) -> tuple[Iterator[bytes], int | None]:
    """Raw ``freecap.pose_results`` frames of a recording directory or ``.fcr`` file, and their count.

    The count comes from the recording's manifest (None when unknown).
    """
    p = Path(source)
    if p.is_dir():
        try:
            rec = Recording(p)
        except (FileNotFoundError, ValueError) as exc:
            raise ExportError(str(exc)) from None
        if RESULTS_STREAM not in rec.streams:
            raise ExportError(f"{p}: the recording has no {RESULTS_STREAM!r} stream (streams: {rec.streams}); "
                              "record while the solver runs (freecap up + freecap record)")
        count = rec.manifest.get("streams", {}).get(RESULTS_STREAM, {}).get("frames")
        return rec.iter_bytes(RESULTS_STREAM), count
    if p.is_file() and p.suffix == ".fcr":
        return _iter_fcr(p), None
    raise ExportError(f"{p}: neither a recording directory nor a .fcr stream file")


def read_results(source, *, progress: bool = True) -> list[PoseResults]:
    """Every decodable PoseResults frame of ``source`` (others are skipped and counted on stderr)."""
    payloads, count = open_results(source)
    bar = ProgressBar(count, "reading results") if progress else None
    out, bad = [], 0
    for payload in payloads:
        try:
            fr = schema.decode(payload)
        except schema.WireError:
            bad += 1
            continue
        if isinstance(fr, PoseResults):
            out.append(fr)
        else:
            bad += 1
        if bar:
            bar.advance()
    if bar:
        bar.close()
    if bad:
        print(f"export: skipped {bad} frames that are not freecap.pose_results", file=sys.stderr)
    return out


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temp file, fsync and rename (no half-written files)."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def export(source, out_dir, fmt: str, *, persons=None, units: str = "cm", fps=None, progress: bool = True,
           skeleton: str = "smpl") -> list[dict]:
    """Export every person (or those in ``persons``) of ``source`` into ``out_dir``; rows per file."""
    results = read_results(source, progress=progress)
    if not results:
        raise ExportError(f"{source}: no pose results to export")
    tracks = collect_tracks(results, fps=fps)
    if persons:
        missing = sorted(set(persons) - set(tracks))
        if missing:
            raise ExportError(f"persons {missing} not in the recording (has {sorted(tracks)})")
        tracks = {k: v for k, v in tracks.items() if k in set(persons)}
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    bar = ProgressBar(len(tracks), f"writing {fmt}") if progress else None
    for pid in sorted(tracks):
        tr = tracks[pid]
        path = out / f"person_{pid}{SUFFIX[fmt]}"
        data = export_bytes(tr, fmt, units=units, skeleton=skeleton)
        write_atomic(path, data)
        rows.append({"person_id": pid, "file": str(path), "format": fmt, "frames": tr.num_frames,
                     "observed_frames": int(tr.observed.sum()), "fps": tr.fps, "bytes": len(data)})
        if bar:
            bar.advance()
    if bar:
        bar.close()
    return rows


#: Streams of a recording that go into a Rerun export besides the results (fnmatch patterns).
RRD_STREAMS = ("lidar.*.points", "camera.*.estimate")


def export_rrd(source, out, *, progress: bool = True, smpl_model: str | None = None) -> dict:
    """Write ``source``'s results (and, for a recording directory, its LiDAR sweeps and camera estimates)
    into one ``.rrd`` file; returns the row of the written file."""
    import fnmatch
    import tempfile

    from services.outputs.rerun_log import RerunLog, open_stream, smpl_mesh_fn

    out = Path(out)
    path = out if out.suffix == ".rrd" else out / "recording.rrd"
    path.parent.mkdir(parents=True, exist_ok=True)
    p = Path(source)
    extra: list[str] = []
    if p.is_dir():
        try:
            extra = [s for s in Recording(p).streams if any(fnmatch.fnmatch(s, pat) for pat in RRD_STREAMS)]
        except (FileNotFoundError, ValueError) as exc:
            raise ExportError(str(exc)) from None
    results = read_results(source, progress=progress)
    if not results:
        raise ExportError(f"{source}: no pose results to export")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        stream = open_stream(f"save {tmp}")
        log = RerunLog(stream, mesh_fn=smpl_mesh_fn(smpl_model))
        for r in results:
            log.log_results(r)
        rec = Recording(p) if extra else None
        for name in extra:
            for fr in rec.iter_frames(name):
                log.log(fr)
        stream.flush()
        stream.disconnect()
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return {"file": str(path), "format": "rrd", "frames": len(results), **log.logged, "bytes": path.stat().st_size}


def _run(args) -> int:
    if args.format == "rrd":
        try:
            row = export_rrd(args.source, args.output, progress=not args.quiet, smpl_model=args.smpl_model)
        except (ExportError, FreeCapError, RuntimeError) as exc:
            print(f"freecap export: {exc}", file=sys.stderr)
            return 2
        print(json.dumps({"rows": [row]}) if args.json else
              f"{row['file']}: {row['results']} results, {row['sweeps']} sweeps, {row['estimates']} camera estimates "
              f"({row['bytes']} bytes)")
        return 0
    try:
        rows = export(args.source, args.output, args.format, persons=args.person, units=args.units,
                      fps=args.fps, progress=not args.quiet, skeleton=args.skeleton)
    except (ExportError, FreeCapError) as exc:
        print(f"freecap export: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps({"rows": rows}))
    else:
        for r in rows:
            print(f"person {r['person_id']}: {r['file']} ({r['frames']} frames at {r['fps']:g} Hz, {r['bytes']} bytes)")
    return 0


def register(sub) -> None:
    p = sub.add_parser("export", help="export captured motion per person as BVH, SMPL (.npz) or JSON, or a Rerun .rrd",
                       description=__doc__.split("\n\n")[1] if __doc__ else None)
    p.add_argument("source", metavar="RECORDING_OR_RESULTS", help="a recording directory or a results .fcr file")
    p.add_argument("--format", "-f", choices=("bvh", "smpl", "json", "rrd"), required=True)
    p.add_argument("-o", "--output", required=True,
                   help="output directory (one file per person); rrd: FILE.rrd or a directory")
    p.add_argument("--person", type=int, action="append", help="only this person id (repeatable)")
    p.add_argument("--units", choices=("cm", "m"), default="cm", help="BVH length unit (default cm)")
    p.add_argument("--skeleton", choices=("smpl", "humanoid"), default="smpl",
                   help="BVH joint names: smpl (default) or humanoid (Mixamo/Unity: mixamorig:Hips ...)")
    p.add_argument("--fps", type=float, default=None, help="capture rate in Hz (default: from the timestamps)")
    p.add_argument("--smpl-model", default=os.environ.get("FREECAP_SMPL_MODEL") or None, metavar="PATH",
                   help="rrd: your licensed SMPL file, to log meshes (default $FREECAP_SMPL_MODEL)")
    p.add_argument("--json", action="store_true", help='print {"rows": [...]} on stdout')
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)
