"""Real Chromium phone pages whose clocks are 5 s ahead and 5 s behind join the live system and are matched.

The live system runs as real processes on a real Zenoh session on loopback: the LiDAR ingestor replays the
synthetic scene ``mixed5`` from a start gate (tests/services/livekit.py ``StartGate``), the camera ingestor
(``camera-ingest --camera phone``, service ``camera-live``) serves the project's phone page and WebSocket,
and the matcher, fuser and solver are their own processes. Two pages in headless Chromium join it, each with
its clock (``performance.timeOrigin``) moved by an init script over the DevTools protocol before the page
loads: +5 s and -5 s, far beyond the matcher's +-0.3 s offset search.

Each page's camera films the scene: the init script hands the page (in place of ``getUserMedia``'s camera) a
canvas stream that shows, at each instant, the frame of the scene's static camera ``cam0`` that is due at
that instant of the LiDAR's replay (from the gate's epoch, on this machine's clock, which the page's skew does
not touch), as a bar code of its index (tests/fixtures/frame_code_pose.py). The camera ingestor runs a
stand-in pose model (``--pose-model``) that reads the code and returns that frame's 2D people, so the matcher
sees the scene's own detections. Everything else is the shipped pipeline: the page's clock exchange and
capture stamps, the ingestor's host-clock stamping and its move onto the LiDAR's declared time base, the
matcher's search, the fuser, the solver.

Asserted from outside (the bus: keypoint frames, estimates, fused joints, SMPL results, the camera ingestor's
status): each phone's clock offset estimate within 50 ms of its true skew; its frames stamped within 0.1 s of
the instant their content was due; matched to the right people (95 % of the matches used) within its
first 30 frames; the matcher's refined clock offset within its 0.3 s search of the frames' true offset; fused
with the LiDAR and solved. Conditions are waited for, never timed. Slow (start-up of five services and the
browser: about a minute). No data download; needs Debian's Chromium (``apt-get install -y chromium``), skipped with that reason
otherwise.
"""

from __future__ import annotations

import collections
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from fixtures.chromium import CHROMIUM, SKIP_REASON, headless_chromium
from fixtures.frame_code_pose import CODE_JS, draw_frame_code, write_frame_code_model

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import livekit as lk  # noqa: E402

from freecap_core.frames import CameraKeypoints  # noqa: E402
from freecap_core.fusion import clock_provisional, fusable  # noqa: E402
from services.bus import keys  # noqa: E402
from services.bus.hoptrace import HOP_TRACE_ENV, load_marks  # noqa: E402
from services.bus.session import free_port  # noqa: E402

SKEWS_S = {"ahead": 5.0, "behind": -5.0}
SCENE, SEED, SECONDS, CAMERA = "mixed5", 0, 30.0, "cam0"
W, H = 640, 360           # the page's JPEGs (the scene's 1920 x 1080 camera, scaled by 1/3)
MAX_PEOPLE = 5            # people per frame the stand-in model returns (6 would make MoveNet tile the frame)
FPS = 10                  # the page's frame rate
CLOCK_TOL_S = 0.05        # a page's measured clock offset against its true skew (same machine: RTT ~1 ms)
STAMP_TOL_S = 0.1         # a frame's stamp against the instant its content was due: the scene's 33 ms frame
                          # period held on the canvas + the canvas stream's presentation delay
OFFSET_TOL_S = 0.3        # the matcher's refined clock offset against the frames' true offset (LiDAR minus
                          # stamp): inside its +-0.3 s search (a phone the exchange had not synced is 3-5 s off).
                          # Its refit over a phone's first 10-20 matched frames wandered up to 0.18 s from the
                          # truth in 9 runs: the matcher's precision, not the phone path's (the stamps: 50 ms)
RIGHT_SHARE = 0.95        # of a phone's used matches right (a phone's 10-25 matched frames: 50-130 matches of
                          # 5 people); in 9 runs one estimate had 2 of its 3 matches wrong, the others none
MATCHED_FRAMES = 10       # matched frames of each phone to judge its offsets by
FRAMES_TO_MATCHED = 30    # a phone is matched within its first 30 keypoint frames (3 s at 10 fps)
JOIN_MISSES = 8           # a phone's fusable estimates missed for the join itself before its first fused one: those on
                          # their way when the first made it worth waiting for (`unusable` at their LiDAR frames'
                          # release: its lag plus matching delay times its rate) or waited for its lag alone while it
                          # settled (`settling`): 0-5 in 20 phones at load 7-17. Not counted: views the fuser waited
                          # for that came later than the wait, or while the phone was `late` (its matcher's delay beyond
                          # the wait, after it settled): this machine's load, said in /status. Before, the acquisition's
                          # delays made it `late` at its first fusable estimate (20 of 20 phones; 4-100 missed)


def _camera_frames():
    """The scene's cam0 frames on the page's 640 x 360 px: [(true LiDAR time s, keypoints (D, 17, 2) px,
    true person id (D,))], at most MAX_PEOPLE detections each (false positives dropped first)."""
    from freecap_core.synthetic import build_scene

    scene = build_scene(SCENE, seed=SEED, seconds=SECONDS)
    truth = scene.ground_truth.cameras[CAMERA]
    s = W / truth.width
    frames = [f for f in scene.iter_frames(points=False) if isinstance(f, CameraKeypoints) and f.camera_id == CAMERA]
    out = []
    for k, fr in enumerate(frames):
        pid = truth.detection_persons(k)
        keep = np.argsort(pid < 0, kind="stable")[:MAX_PEOPLE]  # true people first, then false positives
        keep = keep[np.isfinite(fr.keypoints[keep]).all(axis=2).sum(axis=1) >= 2]
        out.append((float(truth.t_lidar[k]), (fr.keypoints[keep] + 0.5) * s - 0.5, pid[keep]))
    return out, float(truth.K[0, 0] * s)


def _init_script(epoch: float, t_content: list[float], skew_s: float) -> str:
    """The page's camera: a canvas showing the code of the scene frame due now on the LiDAR's replay (host
    clock: ``Date.now``, which the skew leaves alone), and its clock moved by ``skew_s``."""
    return f"""(() => {{
  {CODE_JS}
  const EPOCH = {epoch!r}, LOOP = {SECONDS!r}, T = {json.dumps(t_content)};
  const canvas = document.createElement("canvas"); canvas.width = {W}; canvas.height = {H};
  const ctx = canvas.getContext("2d");
  let shown;
  function due() {{
    const s = Date.now() / 1000 - EPOCH; if (s < 0) return null;
    const ls = s % LOOP; let lo = -1, hi = T.length;   // the last frame with T[k] <= ls
    while (hi - lo > 1) {{ const m = (lo + hi) >> 1; if (T[m] <= ls) lo = m; else hi = m; }}
    return lo < 0 ? null : lo;
  }}
  function draw() {{ const i = due(); if (i !== shown) {{ drawFrameCode(ctx, i, {W}, {H}); shown = i; }} }}
  draw(); setInterval(draw, 4);
  const stream = canvas.captureStream(60);
  navigator.mediaDevices.getUserMedia = async () => stream;
  Object.defineProperty(performance, "timeOrigin", {{value: performance.timeOrigin + {skew_s * 1000.0!r},
                                                    configurable: true}});
}})();"""


def _identify(kp: CameraKeypoints, frames):
    """(frame index, true person id of each detection) of a published phone keypoint frame: the scene frame
    within 1 s of its stamp whose people it carries (each detection within 0.5 px of one of them), or None."""
    ls = kp.t % SECONDS
    k0 = int(np.searchsorted([f[0] for f in frames], ls))
    a = np.asarray(kp.keypoints)[:, None]                                   # (D, 1, 17, 2) px
    for k in sorted(range(max(0, k0 - 30), min(len(frames), k0 + 30)), key=lambda k: abs(frames[k][0] - ls)):
        ref, pid = frames[k][1], frames[k][2]
        if len(ref) != kp.num_detections or not len(ref):
            continue
        diff = np.abs(a - ref[None])                                        # (D, D, 17, 2); NaN: unseen
        both_unseen = np.isnan(a) & np.isnan(ref[None])
        gap = np.where(both_unseen, 0.0, np.where(np.isnan(diff), np.inf, diff)).max(axis=(2, 3))
        if (gap.min(axis=1) <= 0.5).all():
            return k, pid[gap.argmin(axis=1)]
    return None


def join_trace(cid: str, est_items, fused_items, marks, statuses, kp_items=(), max_dt_s: float = 0.05) -> dict:
    """Where a phone's fusable estimates went before its first fused result (report only, never asserted).

    Per fusable estimate of ``cid`` that reached the fuser (its ``estimate_recv`` mark) up to the first fused
    frame with the phone: ``no_lidar``: no LiDAR frame within ``max_dt_s`` of its ``t_lidar``; ``given``: a LiDAR
    frame within it was released after the estimate came and the fuser handed the view to ``Fuser.process`` (its
    ``given_camera`` mark: ``used`` if that frame's fused persons name the phone, ``not_used`` if the core left it
    out), or the shedding level left it out (``shed``), or it was not handed: ``queued`` (the worker took the
    estimate from the inbox, its ``estimate_start`` mark, after every such frame went; before the fuser took queued
    camera items first, these read ``given_not_used``: 6 of 6 such verdicts in 5 runs at load 2-8,
    docs/experiments/phone-unused-2026-12-21f.md), ``not_alive`` (taken before one of them went, but the phone had
    no liveliness token at the fuser then: no ``wait_*`` mark for it at that release; the fuser offers the views of
    live cameras only), else ``not_taken`` (neither: not the frame's bracketing view, or its keypoint frame not yet
    in; docs/experiments/given-not-taken-2026-12-21f.md); else ``missed:<kind>_<state>``: every such frame was released before, the kind and state the fuser's
    ``wait_*`` mark gave the phone at the last of those releases (``settled`` / ``settling`` / ``late`` /
    ``unusable``; ``open``: not passed). Also the kinds of all LiDAR releases in that span, and the fuser status
    (matching delay, lag, late) at the first fusable estimate and at the first fused frame."""
    recv = {s: w for e, src, s, _, w in marks if e == "estimate_recv" and src == cid}
    taken = {s: w for e, src, s, _, w in marks if e == "estimate_start" and src == cid}  # the worker took it then
    release = {s: (t, w) for e, src, s, t, w in marks if e == "release" and not src.startswith(("phone", "cam"))}
    lidar_recv = {s: w for e, src, s, _, w in marks if e == "recv" and not src.startswith(("phone", "cam"))}
    kind = {s: e[5:] for e, src, s, _, _ in marks if e.startswith("wait_") and src == cid}
    shed = {s for e, src, s, _, _ in marks if e == "shed_camera" and src == cid}  # LiDAR frames a level left it out of
    handed = {(s, round(t, 6)) for e, src, s, t, _ in marks if e == "given_camera" and src == cid}  # (LiDAR seq, view t)
    used = {f.seq for _, f, _ in fused_items if any(cid in s for s in f.sensors)}
    w_fused = min((w for _, f, w in fused_items if any(cid in s for s in f.sensors)), default=math.inf)
    es = sorted({e.seq: e for _, e, _ in est_items if e.camera_id == cid}.values(), key=lambda e: e.seq)
    fus = [e for e in es if fusable(e) and e.seq in recv and recv[e.seq] <= w_fused + 1.0]
    lid_t = np.array([t for t, _ in release.values()])
    lid_s = np.array(list(release))
    kp_wall = {f.seq: w for _, f, w in kp_items if f.camera_id == cid}
    est_wall = {}
    for _, e, w in est_items:
        if e.camera_id == cid:
            est_wall.setdefault(e.seq, w)
    out = collections.Counter()
    # (seq, status, matching delay ms as the test saw it, verdict, est arrival - last release ms, and for the LiDAR
    # frame released last of those within max_dt: the view's LiDAR time after it ms (its phase), the keypoint frame's
    # arrival after the LiDAR frame's ms (the source path and the phase), the LiDAR frame's hold ms (release - arrival))
    per = []
    for e in es:
        if e.seq not in recv or recv[e.seq] > w_fused + 1.0:
            continue
        delay = round(1e3 * (est_wall[e.seq] - kp_wall[e.seq])) if e.seq in kp_wall and e.seq in est_wall else None
        near = lid_s[np.abs(lid_t - e.t_lidar) <= max_dt_s] if len(lid_t) else []
        margin = round(1e3 * (recv[e.seq] - max(release[s][1] for s in near))) if len(near) else None
        if not fusable(e):
            per.append((e.seq, e.status, delay))
            continue
        if not len(near):  # with the LiDAR-time gap to the nearest LiDAR frame the fuser took, ms
            v = f"no_lidar:{round(1e3 * float(np.min(np.abs(lid_t - e.t_lidar)))) if len(lid_t) else None}"
        elif any(release[s][1] >= recv[e.seq] for s in near):
            mine = [s for s in near if (s, round(e.t_lidar, 6)) in handed]
            went = [s for s in near if release[s][1] >= recv[e.seq]]  # the frames that went after it came
            v = ("given_used" if any(s in used for s in mine) else "given_not_used" if mine else
                 "given_shed" if any(s in shed for s in near) else
                 "given_queued" if all(taken.get(e.seq, math.inf) > release[s][1] for s in went) else
                 "given_not_alive" if any(s not in kind for s in went if taken.get(e.seq, math.inf) <= release[s][1])
                 else "given_not_taken")
        else:
            v = f"missed:{kind.get(max(near, key=lambda s: release[s][1]), 'not_alive')}"
        out[v.split(":")[0] if v.startswith("no_lidar") else v] += 1
        last = max(near, key=lambda s: release[s][1]) if len(near) else None
        when = (round(1e3 * (e.t_lidar - release[last][0])),
                round(1e3 * (kp_wall[e.seq] - lidar_recv[last])) if e.seq in kp_wall and last in lidar_recv else None,
                round(1e3 * (release[last][1] - lidar_recv[last])) if last in lidar_recv else None) if last is not None \
            else (None, None, None)
        per.append((e.seq, e.status, delay, v, margin, *when))
    w0 = recv[fus[0].seq] if fus else math.inf
    span = collections.Counter(kind.get(s, "not_alive") for s, (_, w) in release.items() if w0 <= w <= w_fused)

    def st(w):
        got = [s for ws, s in statuses if ws <= w]
        if not got:
            return None
        s = got[-1]
        return {**{k: s.get(k, {}).get(cid) if isinstance(s.get(k), dict) else (cid in s.get(k, ())) for k in
                   ("camera_lag_ms", "camera_matching_delay_ms", "cameras_late", "cameras_shed")},
                "shed_level": s.get("shed_level"), "frames_by_shed_level": s.get("frames_by_shed_level")}
    # the phone's liveliness token at the fuser: runs of LiDAR releases after its first wait_* mark with none for it
    # (its token gone there: the fuser offers and waits for live cameras only), as (first seq, last seq, s, estimates
    # that came meanwhile; a run to the last release is the phone leaving at the end: not counted); one such 0.6-s gap
    # was seen in 24 joins (docs/experiments/given-not-taken-2026-12-21f.md), none in 22 (phone-join-lag-2026-12-22.md)
    token_gaps, gap = [], None
    rel_order = sorted(release, key=lambda s: release[s][1])
    first_alive = next((i for i, s in enumerate(rel_order) if s in kind), len(rel_order))
    for s in rel_order[first_alive:]:  # a run to the last release is the phone leaving at the end: not a gap
        if s not in kind:
            gap = [s, s] if gap is None else [gap[0], s]
        elif gap is not None:
            w0g, w1g = release[gap[0]][1], release[gap[1]][1]
            token_gaps.append((gap[0], gap[1], round(w1g - w0g, 2), sum(w0g <= w <= w1g for w in recv.values())))
            gap = None
    # after the first fused frame, to the end: the LiDAR frames fused with the phone among those released, and what
    # the releases took the phone for (how it contributes once joined, not only when it first does)
    after = [s for s, (_, w) in release.items() if w >= w_fused]
    return {"fusable_estimates": dict(sorted(out.items())), "releases_by_phone_kind": dict(sorted(span.items())),
            "status_at_first_fusable": st(w0), "status_at_first_fused": st(w_fused),
            "s_fusable_to_fused": round(w_fused - w0, 2) if fus else None,
            "after_first_fused": {"releases": len(after), "fused_with_phone": sum(s in used for s in after),
                                  "by_phone_kind": dict(sorted(collections.Counter(
                                      kind.get(s, "not_alive").split("_")[0] for s in after).items()))},
            "token_gaps": token_gaps, "per_estimate": per}


def test_the_frame_code_stand_in_gives_the_scene_people_through_the_shipped_pipeline(tmp_path):
    """The stand-in model behind ``--pose-model`` (MoveNet multipose + the default lightning refinement, as
    ``camera-live`` runs it) returns the coded frame's people from a JPEG of the code, and no one without one."""
    import cv2

    from freecap_core.movenet import MoveNetConfig, MoveNetPose

    frames, _ = _camera_frames()
    model = tmp_path / "frame-code-pose.onnx"
    write_frame_code_model(model, [kp for _, kp, _ in frames], (W, H))
    pose = MoveNetPose(MoveNetConfig(multipose=str(model)))

    def people(img):
        jpg = cv2.imdecode(cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 75])[1], cv2.IMREAD_COLOR)
        return pose.process(jpg).keypoints

    for k in (0, 1, 417, len(frames) - 1):
        got, ref = people(draw_frame_code(k, (W, H))), frames[k][1]
        assert got.shape == ref.shape
        np.testing.assert_allclose(got, ref, atol=1e-3)  # float32 table; the refinement kept none of its own
    assert len(people(draw_frame_code(None, (W, H)))) == 0
    broken = draw_frame_code(5, (W, H))
    broken[-20:, :20] = 235 - broken[-20:, :20] + 16  # bit 0 flipped: it no longer complements bit 12
    assert len(people(broken)) == 0


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason=SKIP_REASON)
def test_phone_pages_with_wrong_clocks_are_matched_and_fused_by_the_live_system(tmp_path):

    frames, focal_px = _camera_frames()
    model = tmp_path / "frame-code-pose.onnx"
    write_frame_code_model(model, [kp for _, kp, _ in frames], (W, H))
    fov_deg = math.degrees(2 * math.atan((W / 2) / focal_px))  # the page sends focal_px = (w / 2) / tan(fov / 2)
    hub, pport, token = lk.hub_endpoint(), free_port(), "chromium-clock-test"
    env = {"FREECAP_PHONE_TOKEN": token, "XDG_CONFIG_HOME": str(tmp_path / "config")}
    session = lk.open_hub_session(hub)  # the test's session is the hub the services join
    gate = lk.StartGate(tmp_path)
    kps = lk.Collector(session, keys.camera_keypoints("default"))
    ests = lk.Collector(session, keys.camera_estimate("default"))
    fused = lk.Collector(session, keys.fused_joints("default"))
    results = lk.Collector(session, keys.smpl_results("default"))
    fuser_status: list = []  # (wall s, the fuser's status payload): its late / lag / delay figures as the phones join
    session.declare_subscriber(keys.status("default", "fuser"),
                               lambda s: fuser_status.append((time.time(), s.payload.to_bytes())))
    bus = ["--hub", hub]
    procs = [
        lk.Proc(["lidar-ingest", *bus, "--scene", SCENE, "--seed", str(SEED), "--seconds", str(SECONDS), "--loop",
                 *gate.argv], name="lidar-ingest", logdir=tmp_path),
        lk.Proc(["camera-ingest", *bus, "--camera", "phone", "--pose-model", str(model), "--phone-http",
                 "--phone-host", "127.0.0.1", "--phone-port", str(pport)], name="camera-live", logdir=tmp_path, env=env),
        lk.Proc(["matcher", *bus], name="matcher", logdir=tmp_path,
                env={HOP_TRACE_ENV: str(tmp_path / "hops")}),  # its start / cpu / publish marks: each estimate's CPU and wall
        # no load shedding, so that whether the phones reach fusion does not depend on this machine's load
        # (the shedding itself: tests/services/stages/test_fuser.py)
        lk.Proc(["fuser", *bus, "--no-shedding"], name="fuser", logdir=tmp_path,
                env={HOP_TRACE_ENV: str(tmp_path / "hops")}),  # its release marks: why a phone view missed
        lk.Proc(["solver", *bus], name="solver", logdir=tmp_path),
    ]

    def logs() -> str:
        return "\n".join(f"--- {p.name}\n{p.output()[-2000:]}" for p in procs)

    try:
        try:
            lk.wait_services(session, "default", ["camera-live", "matcher", "fuser", "solver"], timeout=180)
            epoch = gate.open(session, instances={"lidar-ingest": 1})  # wall s of LiDAR time 0 (t0 = 0: a scene)
        except TimeoutError:
            raise AssertionError("the services did not start:\n" + logs()) from None
        t_content = [t for t, _, _ in frames]

        with headless_chromium(tmp_path / "profile") as browser:
            cdp = browser.cdp
            for skew in SKEWS_S.values():  # both pages at once
                _, sid = cdp.open_page("about:blank", new_window=True)
                cdp.call("Page.enable", session=sid)
                cdp.call("Page.addScriptToEvaluateOnNewDocument", {"source": _init_script(epoch, t_content, skew)},
                         session=sid)
                cdp.call("Page.navigate", {"url": f"http://127.0.0.1:{pport}/phone?fps={FPS}&fov_deg={fov_deg:.5f}"
                                                  f"&token={token}"}, session=sid)

            def matched(cid):
                return [e for e in ests.frames() if e.camera_id == cid and e.status in ("ok", "tracking")
                        and len(e.matches)]

            def fused_phones():
                return {c for f in fused.frames() for s in f.sensors for c in s if c.startswith("phone-")}

            def solved_phones():
                return {c for r in results.frames() for p in r.persons for c in p.sensors if c.startswith("phone-")}

            def done():
                cids = {f.camera_id for f in kps.frames()}
                if len(cids) < len(SKEWS_S) or any(len(matched(c)) < MATCHED_FRAMES for c in cids):
                    return None
                return fused_phones() >= cids and solved_phones() >= cids
            try:
                lk.wait_for(done, 200, every=0.5, what=f"{MATCHED_FRAMES} matched frames of each phone, fused, solved")
            except TimeoutError:
                raise AssertionError(("phones not matched, fused and solved", sorted({(e.camera_id, e.status)
                                      for e in ests.frames()}), fused_phones(), solved_phones(), logs())) from None
            st = lk.latest_status(session, "default", "camera-live")

        live = st  # its status map: service counters and status_extra (cameras, phone)
        phone_cams = {cid: c for cid, c in live["cameras"].items() if cid.startswith("phone-")}
        assert len(phone_cams) == len(SKEWS_S), live["cameras"]
        # each phone's clock offset (host minus phone) is its page's skew, negated: one each
        offsets = sorted(c["clock"]["offset_ms"] / 1e3 for c in phone_cams.values())
        assert np.allclose(offsets, sorted(-s for s in SKEWS_S.values()), atol=CLOCK_TOL_S), offsets
        for c in phone_cams.values():
            assert c["clock"]["source"] == "sync" and c["clock"]["uncertainty_ms"] < 1e3 * CLOCK_TOL_S, c["clock"]
            assert c["clock"]["lidar_time_base"] == {"epoch_wall": epoch, "t0": 0.0}, c["clock"]

        by_seq = {(f.camera_id, f.seq): f for f in kps.frames()}
        report = {}
        for cid in phone_cams:
            # a page that sends before the camera ingestor has the LiDAR's declared time base (the LiDAR ingestor's
            # status, once a second) is stamped on the host clock, flagged so (t_lidar_base false): only its first
            # frames may be, and those are not on the scene's time (3 of 8 idle runs, 2026-12-22: 4 of 33 frames);
            # nor are frames stamped before the gate's epoch (LiDAR time < 0: the page shows no scene yet)
            mine = sorted((f for (c, _), f in by_seq.items() if c == cid), key=lambda f: f.seq)
            first_on_base = next((i for i, f in enumerate(mine) if f.t_lidar_base), len(mine))
            assert all(f.t_lidar_base for f in mine[first_on_base:]), (cid, "host-clock stamps after the base came")
            seen = {f.seq: _identify(f, frames) for f in mine[first_on_base:] if f.t >= 0.0}
            known = {s: v for s, v in seen.items() if v is not None}
            assert len(known) >= 0.9 * len(seen), (cid, len(known), len(seen))  # the people are the scene's
            # stamps (on the LiDAR's time base) against the instant their content was due
            stamp_err = [(by_seq[cid, s].t - frames[k][0] + SECONDS / 2) % SECONDS - SECONDS / 2
                         for s, (k, _) in known.items()]
            assert np.median(np.abs(stamp_err)) < STAMP_TOL_S, (cid, np.percentile(stamp_err, [5, 50, 95]))
            es = [e for e in ests.frames() if e.camera_id == cid]
            ok = matched(cid)
            # the right people: of the matches the fuser takes (ok / tracking), at least RIGHT_SHARE
            pairs = [(e, lid, known[e.seq][1][d]) for e in ok if e.seq in known for lid, d in e.matches]
            wrong = [(e.seq, e.status, int(lid), int(truth)) for e, lid, truth in pairs if lid != truth]
            assert pairs and len(wrong) <= (1 - RIGHT_SHARE) * len(pairs), (cid, "wrong matches", wrong, len(pairs))
            assert sum(e.seq in known for e in ok) >= MATCHED_FRAMES
            # the matcher's offset (LiDAR minus stamp) against the frames' own (content instant minus stamp)
            true_off = -float(np.median(stamp_err))
            off = float(np.median([e.clock_offset_s for e in ok[-MATCHED_FRAMES:]]))
            assert abs(off - true_off) < OFFSET_TOL_S, (cid, off, true_off)
            assert all(e.clock_in_range for e in ok), cid
            first_ok = min(e.seq for e in ok)
            assert first_ok < FRAMES_TO_MATCHED, (cid, first_ok)
            row = {"clock_offset_ms": phone_cams[cid]["clock"]["offset_ms"], "first_matched_seq": first_ok,
                   "stamp_err_ms_p5_50_95": np.round(1e3 * np.percentile(stamp_err, [5, 50, 95]), 1).tolist(),
                   "matcher_offset_s": round(off, 4), "true_offset_s": round(true_off, 4), "matched": len(ok),
                   "matches": len(pairs), "wrong": wrong,
                   "estimates": len(es)}
            # keypoint frames of the phone on the bus before its first fused result
            t_fused = min(w for _, g, w in fused.items if any(cid in s for s in g.sensors))
            row["frames_to_fused"] = sum(1 for _, f, w in kps.items if f.camera_id == cid and w <= t_fused)
            # for the record (never asserted: wall time): from its first keypoint frame on the bus to its first
            # matched estimate and first fused result, s
            t_first = min(w for _, f, w in kps.items if f.camera_id == cid)
            t_ok = min(w for _, e, w in ests.items if e.camera_id == cid and e.seq == first_ok)
            row["s_to_matched"], row["s_to_fused"] = round(t_ok - t_first, 2), round(t_fused - t_first, 2)
            # what held the phone between its first match and its first fused result: the seq of its first estimate
            # the fuser may take (freecap_core.fusion.fusable: a pose, ok / tracking, an offset not provisional) and,
            # before it, its estimates' statuses and how many were under a provisional offset
            fus = [e for e in es if fusable(e)]
            first_fusable = min((e.seq for e in fus), default=None)
            before = [e for e in es if first_fusable is None or e.seq < first_fusable]
            row["first_fusable_seq"] = first_fusable
            row["statuses_before_fusable"] = {s: sum(e.status == s for e in before) for s in {e.status for e in before}}
            row["provisional_before_fusable"] = sum(e.has_pose and e.status in ("ok", "tracking")
                                                    and clock_provisional(e) for e in before)
            if first_fusable is not None:
                t_fus = min(w for _, e, w in ests.items if e.camera_id == cid and e.seq == first_fusable)
                row["s_to_fusable"] = round(t_fus - t_first, 2)
            walls = sorted(w for _, f, w in kps.items if f.camera_id == cid)
            row["keypoint_fps"] = round((len(walls) - 1) / max(walls[-1] - walls[0], 1e-9), 2)  # the phone's rate here
            report[cid] = row
    finally:
        for p in procs:
            p.stop()
        session.close()
    marks = load_marks(tmp_path / "hops").get("fuser", [])
    from services.bus.service import decode_status
    statuses = [(w, decode_status(b)) for w, b in fuser_status]
    for cid, row in report.items():
        row["join_trace"] = join_trace(cid, ests.items, fused.items, marks, statuses, kps.items)
        # the phone hub's joins and leaves over the run (2 and 0 until the end: no page reconnected; a reconnect
        # withdraws the phone's token until its new camera's first frame, services/stages/camera_ingest.py)
        row["hub_joined_left"] = [live.get("phone", {}).get("joined"), live.get("phone", {}).get("left")]
    print("phone clock report:", json.dumps(report, default=str))
    for cid, row in report.items():  # the join, and no acquisition delay making the phone late at its first fusable one
        # counted, not timed: of its fusable estimates before the first fused one, those missed for the join itself
        verdicts = [e[3] for e in row["join_trace"]["per_estimate"] if len(e) > 3]
        assert "given_used" in verdicts, (cid, row["join_trace"])
        before = verdicts[:verdicts.index("given_used")]
        assert sum(v in ("missed:unusable_open", "missed:settling_open") for v in before) <= JOIN_MISSES, (cid, row)
        assert not (row["join_trace"]["status_at_first_fusable"] or {}).get("cameras_late"), (cid, row["join_trace"])
