"""``freecap run fuser``: fuse each LiDAR persons frame with the cameras' views of that instant.

Subscribes ``keys.lidar_persons`` (FIFO), ``keys.camera_keypoints`` and ``keys.camera_estimate``
(FIFO, small per-camera buffers keyed by ``seq``) and the cameras' liveliness. For each LiDAR frame
at LiDAR time ``t`` it waits until every live camera's newest view is at or past ``t`` — at most
``--wait-ms`` (default 60 ms: one 30-fps camera period plus matching) after the LiDAR frame arrived —
then, per camera, takes the estimates bracketing ``t`` in LiDAR time (the nearest at or before and the nearest
after, by ``t_lidar`` whatever their arrival order; each ``|t_lidar - t| <= --max-dt-ms``) with the keypoint frames of
the same camera id and ``seq`` as
:class:`freecap_core.fusion.CameraView`, and publishes ``Fuser.process(lidar, views)`` on
``keys.fused_joints``. With no live camera it fuses LiDAR only, at once. A camera whose newest
estimate has no usable pose (still searching, lost, no solution) is not waited for either: it could
not contribute, and waiting for it would only add latency while it acquires.

A camera whose frames come late (a phone: capture, JPEG, Wi-Fi, the host's 2D pose model; 0.3-1.3 s after
the LiDAR frame of the same instant) is waited for that much longer: its **source lag**, measured per camera
from the arrival of its keypoint frames against the LiDAR frames' (:class:`freecap_core.view_timing.ViewSelector`,
"Source lag": the floor of its delay, or its median where that floor is beyond ``--wait-ms``, a camera late by its
path, so that its typical view comes within the wait; ``/status`` ``camera_lag_ms``), is added to its wait, at most
``--max-camera-lag-ms`` (1500 ms).
Without it such a camera's views came after their LiDAR frames had been fused and it was never fused on an
idle machine (only when the fuser fell behind). A camera in its first ``--settle-s`` (2 s) of estimates that
hold its pose (usable or ``ambiguous``: a flip to ``ambiguous`` and back is the same pose fit with a doubt flag, no
new acquisition, so it does not restart the timer) is waited for its source lag only, without the ``--wait-ms`` for matching: right after an
acquisition the matcher refines that camera's clock offset and focal length in a few blocking searches,
so its estimates come late; they are fused whenever they are there in time, and the camera gets the
matching allowance once it has settled. A settling camera whose lag is beyond ``--wait-ms`` (a phone) gets
it at once: every frame waits its lag anyway, the allowance adds little to that, and without it the views of
a camera that late would miss their frames until it settled (a phone would join the fused results 2 s
after it was matched instead of at once). Each camera holds a LiDAR frame for its own wait only (a settling
camera's lag alone, not a settled camera's allowance beside it: ``ViewSelector``, "Max wait").

A camera whose **matching delay** (an estimate's arrival after its own keypoint frame's: the matcher's queue and work,
not the source's path) is beyond ``--wait-ms`` even for its fast estimates is not waited for (``/status``
``cameras_late``, ``degraded``): the **floor** of its delay, the :data:`MATCH_DELAY_FLOOR_QUANTILE` (0.1) of its last :data:`MATCH_DELAY_SAMPLES` fusable estimates (linear
interpolation: between the 2nd and 3rd fastest of 16), is beyond the wait, so at most 2 of its last 16 views came
within it, and waiting for it held every frame the whole wait for views it could not bring (a
matcher behind on a CPU shared with other work: 106-128 of 150 frames released by the timeout). Its views are still
fused whenever they are there when a frame goes; once its fast estimates come within the wait again it is waited for
again (``docs/latency.md``). A camera whose floor is within the wait is waited for its lag plus ``--wait-ms`` like any
settled camera, however slow its median, and those of its views that come in time are fused. Before (2026-12-21e)
the median was compared with the wait: a cliff. A phone whose median was a few ms beyond it (55-64 ms against 60 at
idle) was not waited for at all, not even for its 154-170 ms source lag, so every one of its views missed its LiDAR
frame (23-27 in a row, first fused only when the median dipped), though 11 of those estimates came within the wait (``docs/experiments/phone-wait-2026-12-21e.md``). The cost is bounded as for any waited-for camera:
a frame waits for it at most its lag plus ``--wait-ms``; while its median is beyond the wait most frames go at that
deadline (the p50 moves towards it; the p99 is that deadline already as soon as 1 % of the frames go by it). Only the
fusable estimates (:func:`freecap_core.fusion.fusable`: the views a camera is waited for) of a camera posed for
``--settle-s`` are samples: its steady matching, not its acquisition. A ``searching`` or ``ambiguous`` estimate costs the
matcher's searches and ambiguity checks (140-880 ms each in a Chromium phone's first 10 frames at load 6-13), and its
first ``ok`` ones the refits that follow (31-245 ms); counted with them, every joining phone was ``late`` at its first
fusable estimate (median 91-493 ms, 16 of 16 phones) and missed its LiDAR frames for 4-100 fusable estimates; counting
the first ``ok`` ones, a phone went late for 4-10 of them right after joining
(``docs/experiments/phone-join-2026-12-21d.md``). With fewer than :data:`MATCH_DELAY_MIN_SAMPLES` samples a camera is
waited for as any other. ``/status`` ``camera_matching_delay_ms`` is the median, ``camera_matching_floor_ms`` the floor.

A view that came after its own LiDAR frame went is fused with a LiDAR frame still waiting only within ``--max-dt-ms``
of it (:meth:`freecap_core.view_timing.ViewSelector.views_at` takes whatever views are there when a frame goes):
at 10 Hz and 50 ms no other LiDAR frame is that close (the period is twice ``--max-dt-ms``), and a view paired with a
LiDAR frame farther from its instant would carry the person's motion over the gap (1.4 m/s walking: 14 cm per
100 ms, several times a camera ray's error) as error, which the core does not model; so it is not.

A lag is measured only from views whose clock offset is the camera's: the estimate's ``clock_residual_s``
(the offset the matcher observes) agrees with the offset in use (``clock_offset_s``) within 3 of its sigma, and that
bound (3 sigma + 1 ms) is itself within :data:`DECLARED_OFFSET_TOL_WAITS` of ``--wait-ms``, as for a declared offset
(below): a wide observation (the first arrival residual, sigma ~50 ms) agrees with almost any offset and gives none.
Right after an acquisition the offset in use is provisional (0 until the first refit): a camera whose clock is
0.18 s off then reads a lag of 0.18 s, which is the offset's error, not its path's delay; taken as a lag it made
the camera a "phone", waited for its lag plus ``--wait-ms`` at once, and the LiDAR frames of that second waited
up to 0.24 s for views that the provisional offset dated 0.18 s early (``docs/latency.md``). Such a view is not
fused either, nor is its camera waited for (``freecap_core.fusion.clock_provisional``: its ``t_lidar`` is off by up to
the offset search's range, tens of cm of a walking person's motion; ``docs/fusion.md``). Until the matcher has
observed an offset at all (``clock_residual_s`` NaN: before its first refit and its first 10 frames' arrival
residual) a view gives a lag sample only when its keypoint frame declares its offset (:func:`declared_offset_known`):
stamped on the LiDAR's declared time base (``CameraKeypoints.t_lidar_base``: a phone through its clock sync, once the
LiDAR ingestor has declared its base, needs offset 0) with a known uncertainty (``t_sigma_s``) whose bound
``CLOCK_AGREE_SIGMA * t_sigma_s + CLOCK_AGREE_TOL_S`` is within :data:`DECLARED_OFFSET_TOL_WAITS` of ``--wait-ms``, and
the offset in use 0 within that bound. ``t_sigma_s`` alone declares nothing: a phone synced before the LiDAR declared
its base is stamped on the host clock. Before (2026-12-22) such a phone was fusable (a NaN residual is
not provisional) but gave no sample: its lag stayed 0, so while settling it was not waited for at all and once
settled for ``--wait-ms`` only, and every view of its first 2.7-3.3 s of fusable estimates (load ~10) missed its
LiDAR frame, its keypoint frames coming 0.3-0.5 s after the LiDAR's (``docs/experiments/phone-join-lag-2026-12-22.md``).
A camera on its own clock (a video file, a synthetic scene's camera) declares nothing and keeps the rule above.

The timing policy (views kept per camera, the bracketing views, the bounded wait) is
:class:`freecap_core.view_timing.ViewSelector`, the same as the offline pipeline's; this service adds
the transport: a view is a camera's estimate paired with its keypoint frame (same camera, ``seq`` and
``t``), whichever arrives last, and which cameras are worth waiting for (above).

At most ``--max-pending`` (32: 3.2 s at 10 Hz, above the longest lag plus wait) LiDAR frames wait for
cameras; beyond that the oldest is fused immediately.
When fusion itself falls behind, at most ``--lidar-queue`` (16) LiDAR frames queue and the oldest is
dropped and counted: latency stays bounded (1.6 s at 10 Hz) instead of growing. Before that, under
overload, :class:`freecap_core.shedding.LoadShedder` sheds camera work (refinement, then cameras) by
counted backlog and the status says so (``degraded``, naming the cameras a level leaves out: ``cameras_shed``, and
their views counted ``shed`` in ``views``: the cameras kept are those with the lowest reprojection error, so a phone
that just joined is the first left out); it steps back down when the lower level's measured
cost per frame (this stage's own wall and thread CPU time, recorded per fused frame) fits the LiDAR frame
interval with a margin (a live-path control: offline paths never run this service); ``--no-shedding`` turns
it off. When the last LiDAR
token ends (a replay finished) the shedder returns to level 0 (``LoadShedder.stream_ended``).

``--shard i/n`` (default: none, one fuser for everyone): this process fuses only the LiDAR tracks it owns
among the live fuser shards (:class:`services.bus.shards.ShardSet`, rendezvous hashing of the track id,
re-balanced as shards join or leave); each shard publishes its own persons of a frame, and
:mod:`services.stages.merger` puts the frame back together for the gateway. A shard answers every LiDAR frame
it takes, in LiDAR order (behind the frames waiting for cameras), even with none of its persons; and when
shedding camera work is not enough it thins LiDAR frames by seq (:class:`freecap_core.shedding.FrameThinner`,
the same frames on every shard), answering the ones it sheds, so the merger never waits for them. ``/status``
counts the LiDAR seq numbers missing from what it received (``lidar_seq_gaps``, per sensor).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import math
import threading
import time
from collections.abc import Callable

import numpy as np

from freecap_core.frames import CameraEstimate, CameraKeypoints, FusedPersons, LidarPersons
from freecap_core.fusion import (
    CLOCK_AGREE_SIGMA,
    CLOCK_AGREE_TOL_S,
    USABLE_STATUSES,
    clock_agrees,
    clock_provisional,
    fusable,
)
from freecap_core.shedding import (
    RECOVER_FRAMES,
    THIN_RECOVER_FRAMES,
    FrameThinner,
    LoadShedder,
    SeqGaps,
)
from freecap_core.view_timing import ViewSelector, sample_quantiles

from ..bus import keys, schema
from ..bus.inbox import Item
from ..bus.service import Service
from ..bus.session import BusConfig, LidarStreamEnd, add_bus_arguments, bus_config_from_args, declare_alive, parse_alive
from ..bus.shards import ShardAnswer, ShardSet, encode_answer, lidar_subset, parse_shard

#: Camera frames / estimates kept per camera (about 2 s at 30 fps).
PER_CAMERA_BUFFER = 64
#: Cameras whose view counts ``/status`` keeps (the least recently counted forgotten beyond it: camera ids come
#: from outside, phones join under new ones; the counts outlive a camera that left, ``bench live`` reads them after).
VIEW_COUNTS_KEPT = 256
#: A camera with no estimate for this long (wall s) is not waited for.
STALE_CAMERA_S = 1.0
#: A camera id with no liveliness token that sent nothing for this long (wall s) is forgotten like one that left: a
#: straggler of a camera that left, or a publisher without a token (camera ids come from outside: every table keyed by
#: them stays bounded). 10 s is beyond any wait of the fuser (--wait-ms, the source lag <= MAX_CAMERA_LAG_S) and the
#: keypoint buffer's 2 s at 30 fps.
ORPHAN_CAMERA_S = 10.0
#: A camera is waited for the matching allowance only after this long (wall s) of usable estimates (module docstring).
SETTLE_S = 2.0
#: The longest source lag (s) a LiDAR frame waits for, beyond the matching allowance (module docstring).
MAX_CAMERA_LAG_S = 1.5
#: A camera whose newest view is this close before a LiDAR frame (s, LiDAR clock) has passed it.
PASSED_TOLERANCE_S = 1e-3
#: Estimate statuses that hold the camera's matched pose: the settle timer runs through them (``ambiguous`` is the
#: same pose fit with a doubt: a flip to it and back is no new acquisition, no new blocking refits).
POSED_STATUSES = (*USABLE_STATUSES, "ambiguous")
#: The inbox lanes of the camera items (keypoint frames, estimates).
CAMERA_LANES = ("estimate", "keypoints")
#: Matching delays (s: an estimate's arrival after its keypoint frame's) kept per camera; its delay is their median.
MATCH_DELAY_SAMPLES = 16
#: Samples a camera needs before its matching delay can take it off the wait (fewer: it is waited for as before).
MATCH_DELAY_MIN_SAMPLES = 4
#: The quantile of a camera's matching delays that is its floor: a camera whose floor is beyond the wait is ``late``
#: (not waited for: even its fast estimates, one in ten, come after the wait, so waiting brings practically none of
#: its views); one whose median alone is beyond it is waited for, and its views that come in time are fused.
MATCH_DELAY_FLOOR_QUANTILE = 0.1
#: A keypoint frame declares its camera's clock offset (``declared_offset_known``: stamped on the LiDAR's time base)
#: only when its stamp's error bound (``CLOCK_AGREE_SIGMA * t_sigma_s + CLOCK_AGREE_TOL_S``) is within this fraction
#: of ``--wait-ms`` (0.5: 30 ms at the default 60 ms, a phone's sync with sigma up to 9.7 ms, half a best Wi-Fi round
#: trip up to 19 ms). A lag sample off by that bound moves the frames' wait for the camera by as much; within half the
#: matching allowance a view whose matching takes the other half still comes in time. Beyond it the lag waits for the
#: matcher's observed offset, as for a camera on its own clock.
DECLARED_OFFSET_TOL_WAITS = 0.5
#: ... but never below this (s): a refit's offset (sigma 0.5-1.6 ms on the synthetic scenes, bound <= 6 ms) dates its
#: views at any ``--wait-ms`` (at 2 ms, half the wait would refuse every camera a lag sample and no late camera would
#: ever be waited for).
DECLARED_OFFSET_TOL_FLOOR_S = 0.01


def _posed(est: CameraEstimate) -> bool:
    """Does the estimate hold the camera's matched pose (usable or ``ambiguous``: the same fit with a doubt flag)?
    The settle timer runs while it does (module docstring)."""
    return est.has_pose and est.status in POSED_STATUSES


def _clock_settled(est: CameraEstimate, kp: CameraKeypoints | None, declared_tol_s: float) -> bool:
    """Is the estimate's clock offset (``t_lidar - t``) known to be the camera's, to within ``declared_tol_s`` (s)?
    Its observed offset (``clock_residual_s``) is known, :func:`freecap_core.fusion.clock_provisional` says it
    agrees, and the agreement's bound ``CLOCK_AGREE_SIGMA * clock_residual_sigma_s + CLOCK_AGREE_TOL_S`` (sigma
    unknown: 0, a refit's offset, reported as the observed one) is itself within ``declared_tol_s``: a refit's (or a
    declared) offset always is, a provisional one (0 before the first refit) only when the camera's clock happens to
    be there and the observation is tight. The keypoint frame ``kp`` may declare it (:func:`declared_offset_known`, the
    same bound; module docstring, "lag"): where the matcher has observed nothing yet (NaN), or only widely (a phone's
    arrival residual), a declared offset stands; one the observation contradicts (provisional) does not.

    The bound is the same for both (2026-12-22): before, an observed offset agreed within any sigma, and the matcher's
    first arrival residual of ``cam3`` (``ten_people_4cams``, clock 0.158 s off: observed 0.144 s, sigma 49 ms, bound
    149 ms) let the provisional offset 0 give lag samples of ~0.16 s for 0.2-0.5 s of LiDAR time; the camera became
    late by its path (median lag, waited for at once), and the frames of that second waited for it 75-269 ms (8 of 10
    runs on main), the two or three longest results of a 150-frame ``bench live --quick`` run: its p99
    (``docs/experiments/lat-p99-2026-12-22.md``)."""
    declared = kp is not None and declared_offset_known(est, kp, declared_tol_s)
    if math.isfinite(est.clock_residual_s):
        if clock_provisional(est):
            return False
        sigma = est.clock_residual_sigma_s if math.isfinite(est.clock_residual_sigma_s) else 0.0
        # tight enough to date the view, or declared (a phone's sync: its own bound, whatever the observation's)
        return CLOCK_AGREE_SIGMA * sigma + CLOCK_AGREE_TOL_S <= declared_tol_s or declared
    return declared


def declared_offset_known(est: CameraEstimate, kp: CameraKeypoints, tol_s: float) -> bool:
    """Does the keypoint frame ``kp`` declare the estimate's clock offset, to within ``tol_s`` (s)? Its ``t`` is on the
    LiDAR's declared time base (``t_lidar_base``: the producer moved its stamp there, so the offset is 0) with a
    known uncertainty ``t_sigma_s`` whose bound ``CLOCK_AGREE_SIGMA * t_sigma_s + CLOCK_AGREE_TOL_S`` is within
    ``tol_s``, and the offset in use is 0 within that bound (:func:`freecap_core.fusion.clock_agrees`). A stamp on
    the camera's own clock (``t_lidar_base`` false: a file, a synthetic camera, a phone before the LiDAR declared its
    time base) declares nothing whatever its sigma; a poor sync (sigma 1 s) declares nothing either: its lag samples
    could be off by 3 s."""
    sigma = kp.t_sigma_s
    if not kp.t_lidar_base or sigma is None or CLOCK_AGREE_SIGMA * sigma + CLOCK_AGREE_TOL_S > tol_s:
        return False
    return clock_agrees(est.clock_offset_s, 0.0, sigma)


def _bounded_put(buf: collections.OrderedDict, key, value) -> None:
    """``buf[key] = value``, forgetting the oldest entries beyond ``PER_CAMERA_BUFFER``."""
    buf[key] = value
    while len(buf) > PER_CAMERA_BUFFER:
        buf.popitem(last=False)


def empty_fused(t: float, seq: int) -> FusedPersons:
    """A fused frame with no person (a shard's answer for a LiDAR frame it owns no one of, or shed)."""
    return FusedPersons(t, seq, np.zeros(0, np.int64), np.zeros((0, 24, 3)), np.zeros((0, 24)), np.zeros((0, 23)))


def default_fuser_factory():
    from freecap_core.fusion import Fuser, FusionConfig

    return Fuser(FusionConfig())


def default_view_factory(frame, estimate):
    from freecap_core.fusion import CameraView

    return CameraView(frame=frame, estimate=estimate)


class FuserService(Service):
    """See the module docstring."""

    name = "fuser"

    def __init__(self, bus: BusConfig, *, wait_s: float = 0.06, max_dt_s: float = 0.05, max_pending: int = 32,
                 lidar_queue: int = 16, settle_s: float = SETTLE_S, max_camera_lag_s: float = MAX_CAMERA_LAG_S,
                 shard: tuple[int, int] | None = None,
                 shedding: bool = True, recover_frames: int = RECOVER_FRAMES,
                 factory: Callable[[], object] = default_fuser_factory,
                 view_factory: Callable[[object, object], object] = default_view_factory):
        super().__init__(bus)
        self.wait_s, self.max_dt_s, self.max_pending = wait_s, max_dt_s, max_pending
        self.lidar_queue = lidar_queue
        self.settle_s = settle_s
        #: camera -> wall time of its first estimate with its pose in a row (``_posed``; absent: its newest has none)
        self.posed_since: dict[str, float] = {}
        #: cameras whose newest estimate can be fused (:func:`freecap_core.fusion.fusable`): the ones waited for
        self.fusable_cameras: set[str] = set()
        self.fuser = factory()
        self.view_factory = view_factory
        #: camera views and the LiDAR frames waiting for them (the wait runs on the wall clock of arrival)
        self.views = ViewSelector(history=PER_CAMERA_BUFFER, max_wait_s=wait_s, max_dt_s=max_dt_s,
                                  tolerance_s=PASSED_TOLERANCE_S, max_lag_s=max_camera_lag_s)
        #: wall s at which the oldest waiting frame could first go while camera items were queued (None: it could
        #: not, or nothing was queued): it goes once the items that arrived by then are taken (:meth:`flush`)
        self._held_since: float | None = None
        #: camera -> seq -> (CameraKeypoints, wall time it arrived: the view's source lag is measured from it)
        self.kp: dict[str, collections.OrderedDict] = {}
        self.unpaired: dict[str, collections.OrderedDict] = {}  # camera -> seq -> CameraEstimate before its frame
        self.est_wall: dict[str, float] = {}
        #: camera id -> wall s of its last keypoint frame or estimate (forgetting cameras without a token)
        self.last_seen: dict[str, float] = {}
        #: camera -> its latest matching delays, s (module docstring: an estimate's arrival after its keypoint frame's)
        self.match_delays: dict[str, collections.deque] = {}
        #: camera -> its matching delay (their median), s, updated with each sample: read on every item, computed once
        self._match_delay: dict[str, float] = {}
        #: camera -> the floor of its matching delays (``MATCH_DELAY_FLOOR_QUANTILE``), s: beyond ``wait_s``, ``late``
        self._match_floor: dict[str, float] = {}
        self.alive: dict[str, set[str]] = collections.defaultdict(set)
        #: the live LiDAR tokens; when the last goes the shedder returns to level 0
        self.lidar_end = LidarStreamEnd()
        self._alive_lock = threading.Lock()
        self.fused = 0
        #: camera -> views handed to fusion with a LiDAR frame, and of them those under a provisional clock offset
        #: (not fused: ``clock_provisional``), and the views the shedder left out (``shed``); ``/status`` ``views``
        self.view_counts: collections.OrderedDict[str, dict[str, int]] = collections.OrderedDict()
        self.last_views: dict[str, int] = {}
        #: the fuser shards (None: this process fuses every person)
        self.shards = ShardSet("fuser", *shard) if shard is not None else None
        self.shedder = LoadShedder(recover_frames=recover_frames) if shedding else None
        #: shedding level -> LiDAR frames fused at it (``/status`` ``frames_by_shed_level``: what a run shed, after
        #: its end has reset the level)
        self.frames_by_level: collections.Counter = collections.Counter()
        #: the cameras whose views the shedder left out of the last frame it fused (``/status`` ``cameras_shed``)
        self.cameras_shed: list[str] = []
        #: shards thin LiDAR frames by seq when camera shedding is not enough (see the module docstring)
        self.thinner = (FrameThinner(recover_frames=min(recover_frames, THIN_RECOVER_FRAMES))
                        if shedding and shard is not None else None)
        #: LiDAR seq numbers missing from what this fuser received, per sensor
        self.seq_gaps = SeqGaps()
        self._config = getattr(self.fuser, "config", None)  # the full-work configuration
        #: the same without camera refinement (None: a core without that switch)
        self._lean_config = (dataclasses.replace(self._config, refine_cameras=False)
                             if getattr(self._config, "refine_cameras", False) else None)

    def setup(self) -> None:
        self.lane("lidar", policy="fifo", maxlen=self.lidar_queue, priority=1)
        self.lane("estimate", policy="fifo", maxlen=1024, priority=0)
        self.lane("keypoints", policy="fifo", maxlen=1024, priority=0)
        self.subscribe(keys.lidar_persons(self.site), "lidar")
        self.subscribe(keys.camera_estimate(self.site), "estimate")
        self.subscribe(keys.camera_keypoints(self.site), "keypoints")
        self.subscribe_liveliness(keys.alive(self.site, "camera", "*", "*"), self._on_alive)
        self.subscribe_liveliness(keys.alive(self.site, "lidar", "*", "*"), self.lidar_end.on_alive)
        if self.shards is not None:
            self._tokens.append(declare_alive(self.session, self.site, "shard", self.shards.ident, self.instance))
            self.subscribe_liveliness(ShardSet.watch_key(self.site), self.shards.on_alive)

    def _on_alive(self, key: str, alive: bool) -> None:  # zenoh thread
        p = parse_alive(key)
        if p is not None:
            with self._alive_lock:
                (self.alive[p[1]].add if alive else self.alive[p[1]].discard)(p[2])

    def alive_cameras(self) -> set[str]:
        with self._alive_lock:
            return {c for c, insts in self.alive.items() if insts}

    def matching_delay(self, camera_id: str) -> float:
        """The camera's matching delay, s: the median of its latest samples (module docstring); 0 with fewer than
        :data:`MATCH_DELAY_MIN_SAMPLES`."""
        return self._match_delay.get(camera_id, 0.0)

    def matching_delay_floor(self, camera_id: str) -> float:
        """The floor of the camera's matching delay, s: the ``MATCH_DELAY_FLOOR_QUANTILE`` of its latest samples;
        0 with fewer than :data:`MATCH_DELAY_MIN_SAMPLES`."""
        return self._match_floor.get(camera_id, 0.0)

    def late_cameras(self) -> list[str]:
        """Cameras whose matching delay's floor is beyond ``wait_s`` (even their fast estimates come after the wait):
        not waited for (module docstring)."""
        # a copy first (one C-level call under the GIL): the status thread asks while the worker adds and removes
        return sorted(c for c, d in dict(self._match_floor).items() if d > self.wait_s)

    def live_cameras(self, now: float) -> tuple[list[str], list[str]]:
        """The cameras worth waiting for: those with a token and a recent estimate that has a usable pose, and a
        matching delay within ``wait_s``, as (settled for ``settle_s`` or later than ``wait_s``: waited for their lag
        and ``wait_s``; settling: their lag only)."""
        alive = self.alive_cameras()
        late = set(self.late_cameras())
        usable = [c for c in alive if c in self.fusable_cameras and c in self.posed_since
                  and now - self.est_wall[c] < STALE_CAMERA_S and c not in late]
        settled = [c for c in usable if now - self.posed_since[c] >= self.settle_s or self.views.lag(c) > self.wait_s]
        return settled, [c for c in usable if c not in settled]

    def handle(self, item: Item) -> None:
        wall0 = time.time()
        if item.lane == "lidar":
            fr = self.decode(item, LidarPersons)
            if fr is not None and self.hops is not None:
                self.hops.mark("recv", fr.sensor_id, fr.seq, fr.t, item.t_recv)
                self.hops.mark("start", fr.sensor_id, fr.seq, fr.t, wall0)
            keep = True
            if fr is not None:
                self.seq_gaps.see(fr.sensor_id, fr.seq)
                if self.thinner is not None:
                    keep = self.thinner.observe(fr.seq, self.inbox.sizes().get("lidar", 0))
                if self.shards is not None:  # answered even with none of ours, or shed: nothing waits for it
                    fr = lidar_subset(fr, self.shards.mine(fr.track_ids))
            if fr is not None:
                # in LiDAR order behind the frames waiting for cameras: one shard's answers come in order
                self.views.wait((fr, keep), t=fr.t, since=item.t_recv)
                while self.views.pending > self.max_pending:
                    self._held_since = None  # the oldest goes now: a frame behind it has its own moment
                    self._fuse(*self.views.pop_oldest())
        elif item.lane == "keypoints":
            fr = self.decode(item, CameraKeypoints)
            if fr is not None:
                self.last_seen[fr.camera_id] = time.time()
                _bounded_put(self.kp.setdefault(fr.camera_id, collections.OrderedDict()), fr.seq, (fr, item.t_recv))
                est = self.unpaired.get(fr.camera_id, {}).pop(fr.seq, None)
                if est is not None:  # the estimate came first: no matching delay to speak of
                    self._pair(fr, item.t_recv, est, item.t_recv)
        else:
            est = self.decode(item, CameraEstimate)
            if est is not None:
                # the camera's state first: a view is the camera's newest once paired (tests wait on that)
                self.est_wall[est.camera_id] = self.last_seen[est.camera_id] = now = time.time()
                if self.hops is not None:
                    self.hops.mark("estimate_recv", est.camera_id, est.seq, est.t_lidar, item.t_recv)
                    self.hops.mark("estimate_start", est.camera_id, est.seq, est.t_lidar, wall0)
                self._track_pose(est, now)
                (self.fusable_cameras.add if fusable(est) else self.fusable_cameras.discard)(est.camera_id)
                kp = self.kp.get(est.camera_id, {}).get(est.seq)
                if kp is not None:
                    self._pair(*kp, est, item.t_recv)
                else:
                    _bounded_put(self.unpaired.setdefault(est.camera_id, collections.OrderedDict()), est.seq, est)
        self.flush()

    def _track_pose(self, est: CameraEstimate, now: float) -> None:
        """Since when (wall s) the camera has held a pose; a camera that lost it also loses its matching delay: that
        described its matching before, and after the re-acquisition and the settle it is measured again (waited for
        until then, as a camera that just joined)."""
        if _posed(est):
            self.posed_since.setdefault(est.camera_id, now)
        elif self.posed_since.pop(est.camera_id, None) is not None:
            self.match_delays.pop(est.camera_id, None)
            self._match_delay.pop(est.camera_id, None)
            self._match_floor.pop(est.camera_id, None)

    def _pair(self, kp: CameraKeypoints, kp_arrived: float, est: CameraEstimate, est_arrived: float) -> None:
        """A camera view: the estimate with its own keypoint frame (same seq and capture time); the frame's
        arrival (wall s) is a sample of the camera's source lag when the estimate is usable and its clock offset
        the camera's (a searching camera's ``t_lidar`` has no clock offset yet, a just-acquired one's a
        provisional one: its lag would measure the offset's error; module docstring), and the estimate's arrival
        after it (``est_arrived``, wall s) one of its matching delay."""
        if kp.t == est.t:
            since = self.posed_since.get(est.camera_id)
            # only the views it is waited for, once settled (module docstring, "matching delay")
            if fusable(est) and since is not None and time.time() - since >= self.settle_s:
                d = self.match_delays.get(est.camera_id)
                if d is None:
                    d = self.match_delays[est.camera_id] = collections.deque(maxlen=MATCH_DELAY_SAMPLES)
                d.append(max(0.0, est_arrived - kp_arrived))
                if len(d) >= MATCH_DELAY_MIN_SAMPLES:
                    median, floor = sample_quantiles(d, 0.5, MATCH_DELAY_FLOOR_QUANTILE)
                    self._match_delay[est.camera_id], self._match_floor[est.camera_id] = median, floor
            settled = _clock_settled(est, kp, max(DECLARED_OFFSET_TOL_WAITS * self.wait_s, DECLARED_OFFSET_TOL_FLOOR_S))
            self.views.add(est.camera_id, self.view_factory(kp, est),
                           source_arrived=kp_arrived if fusable(est) and settled else None)

    def tick(self) -> None:
        # forget cameras that left
        now = time.time()
        with self._alive_lock:
            left = [c for c, insts in self.alive.items() if not insts]
            for cam in left:
                self.alive.pop(cam, None)
            left += [c for c, w in self.last_seen.items()
                     if now - w > ORPHAN_CAMERA_S and not self.alive.get(c) and c not in left]
        if self.lidar_end.take_ended(lambda: self.shedder is None or not self.inbox.sizes().get("lidar", 0)):
            if self.shedder is not None:
                self.shedder.stream_ended()  # the LiDAR stream ended, its frames all fused: nothing to shed for
                self.cameras_shed = []  # level 0: no camera is left out
            if self.thinner is not None:
                self.thinner.stream_ended()
        for cam in left:
            forget = getattr(self.fuser, "forget_camera", None)  # test doubles may not keep per-camera state
            if forget is not None:
                forget(cam)
            self.counters.forget(f"camera/{cam}")
            self.kp.pop(cam, None)
            self.unpaired.pop(cam, None)
            self.views.drop_camera(cam)
            self.est_wall.pop(cam, None)
            self.match_delays.pop(cam, None)
            self._match_delay.pop(cam, None)
            self._match_floor.pop(cam, None)
            self.posed_since.pop(cam, None)
            self.fusable_cameras.discard(cam)
            self.last_seen.pop(cam, None)
        self.flush()

    def next_deadline(self) -> float | None:
        """The oldest waiting LiDAR frame's wait ends then (plus 1 ms: ``pop_ready`` releases once it is past);
        None while camera items are queued (no frame goes until they are taken, and taking them flushes: see
        :meth:`flush`)."""
        if not self.views.pending or self.inbox.oldest_arrival(CAMERA_LANES) is not None:
            return None
        settled, settling = self.live_cameras(time.time())
        due = self.views.deadline(settled, lag_only=settling)
        return None if due is None else due + 1e-3

    def flush(self) -> None:
        """Fuse the waiting LiDAR frames the live cameras have passed, or that waited ``wait_s``, once the camera
        items that arrived before the oldest would have gone are taken: a view that has arrived by the moment its
        frame could go is in it, whether the frame goes by time, because its waited cameras have passed it, or
        because it waits for no camera at all; a view that arrives later does not hold it (the hold is bounded)."""
        # the oldest frame may go (``ViewSelector.ready``) while camera items are queued (they came while the worker
        # was busy): that moment is recorded (``_held_since``) and the frame is held while the oldest queued item
        # arrived at or before it. The worker takes the camera lanes first (priority 0, each item followed by a
        # flush), so the frame goes once the items queued at that moment are taken, ~1 ms each, however many have
        # come since: the hold lasts the handling of a backlog already there, never the arrival of new items (a
        # steady stream, a camera flooding its lane: before, nothing went until the lanes were empty, and the output
        # froze while they never were). A burst stops after each fused frame when items came during it (the next
        # frame's own moment). Before (2026-12-21f) only the releases by time were held back: a frame whose waited
        # cameras had all passed it, or that waited for none (every camera ``late``, ``unusable`` or settling with
        # lag 0: a phone that just joined), went at the next camera item's flush, and a view still queued behind
        # that item missed it though it had come before the frame went (``docs/experiments/given-not-taken-2026-12-21f.md``)
        queued = self.inbox.oldest_arrival(CAMERA_LANES)
        if queued is not None and self._held_since is not None and queued <= self._held_since:
            return  # still taking the items that came before the oldest frame could go
        now = time.time()
        settled, settling = self.live_cameras(now)
        while self.views.ready(now, cameras=settled, lag_only=settling):
            queued = self.inbox.oldest_arrival(CAMERA_LANES)
            if queued is not None:
                if self._held_since is None:
                    self._held_since = time.time()
                if queued <= self._held_since:
                    return
            self._held_since = None
            self._fuse(*self.views.pop_oldest())
        self._held_since = None

    def views_for(self, fr: LidarPersons) -> list:
        """Per alive camera, the views bracketing the frame's LiDAR time (``ViewSelector.views_at``)."""
        return self.views.views_at(fr.t, cameras=self.alive_cameras())

    def _shed(self, fr: LidarPersons, views: list) -> list:
        """Apply the shedder's level for this frame: the views kept, refinement on or off."""
        # backlog: LiDAR frames queued behind this one (not those waiting for late cameras: fusing fewer
        # cameras would not make the matchers any faster); the frame's LiDAR time gives the frame interval
        level = self.shedder.observe(self.inbox.sizes().get("lidar", 0), t=float(fr.t))
        self.frames_by_level[level] += 1
        if self._lean_config is not None:
            self.fuser.config = self._config if self.shedder.refine else self._lean_config
        if level < 2:
            self.cameras_shed = []
            return views
        by_cam: dict[str, list] = {}
        for v in views:
            by_cam.setdefault(v.estimate.camera_id, []).append(v)

        def err(c):
            e = [float(v.estimate.reproj_err_px) for v in by_cam[c]]
            return min(x if x == x else float("inf") for x in e)

        keep = sorted(by_cam, key=lambda c: (err(c), c))[: self.shedder.camera_cap(len(by_cam))]
        shed = sorted(set(by_cam) - set(keep))
        self.cameras_shed = shed
        if self.hops is not None:  # which cameras a level held out (a phone that just joined fits worst: its error)
            for cam in shed:
                self.hops.mark("shed_camera", cam, fr.seq, fr.t)
        return [v for v in views if v.estimate.camera_id in keep]

    def _mark_release(self, fr: LidarPersons) -> None:
        """The hop marks of a LiDAR frame's release: ``release``, and per live camera what the frame waited for it
        as (``wait_settled``: its lag plus ``wait_s``, ``wait_settling``: its lag only, ``wait_unusable``: not at
        all) and whether it had passed the frame (``_passed``) or not (``_open``) (``freecap bench live --hops``)."""
        now = time.time()
        self.hops.mark("release", fr.sensor_id, fr.seq, fr.t, now)
        settled, settling = self.live_cameras(now)
        late = set(self.late_cameras())
        for cam in sorted(self.alive_cameras()):
            kind = ("settled" if cam in settled else "settling" if cam in settling else "late" if cam in late
                    else "unusable")
            state = "passed" if self.views.has_passed(cam, fr.t) else "open"
            self.hops.mark(f"wait_{kind}_{state}", cam, fr.seq, fr.t, now)

    def _fuse(self, fr: LidarPersons, keep: bool = True) -> None:
        """Fuse one LiDAR frame (``keep`` False: shed by the thinner, answered with no person)."""
        t0, cpu0 = time.perf_counter(), time.thread_time()
        if self.hops is not None:
            self._mark_release(fr)
        views = []
        shed_level = None  # the shedder's level this frame was fused at (None: not fused through it)
        if not keep or not len(fr.track_ids):
            fused = empty_fused(fr.t, fr.seq)
        else:
            offered = views = self.views_for(fr)
            if self.shedder is not None:
                views = self._shed(fr, views)
                shed_level = self.shedder.level
            kept = set(map(id, views))
            if self.hops is not None:  # the views handed to the core, by their LiDAR time: which ones it was given
                for v in views:
                    self.hops.mark("given_camera", v.estimate.camera_id, fr.seq, v.estimate.t_lidar)
            for v in offered:
                cam = v.estimate.camera_id
                c = self.view_counts.setdefault(cam, {"given": 0, "provisional": 0, "shed": 0})
                self.view_counts.move_to_end(cam)
                if id(v) in kept:
                    c["given"] += 1
                    c["provisional"] += clock_provisional(v.estimate)
                else:
                    c["shed"] += 1
            while len(self.view_counts) > VIEW_COUNTS_KEPT:
                self.view_counts.popitem(last=False)
            try:
                fused = self.fuser.process(fr, views)
            except Exception as exc:
                self.counters.bad(f"lidar/{fr.sensor_id}", f"fusion failed: {type(exc).__name__}: {exc}")
                self.rlog.warning("fuse", "fuser: frame t=%.3f failed: %s: %s", fr.t, type(exc).__name__, exc)
                if self.shards is None:
                    return
                fused = empty_fused(fr.t, fr.seq)  # still answered: the merger counts the frame incomplete
        if self.shards is None:
            payload = schema.encode(fused)
        else:
            payload = encode_answer(fused, ShardAnswer(self.shards.ident, None, shed=not keep))
        wall = time.time()
        self.publish(keys.fused_joints(self.site), payload)
        self.latency.add(time.perf_counter() - t0)
        if shed_level is not None:  # the stage's own cost per frame at its level: the shedder's step-down evidence
            self.shedder.record_cost(shed_level, time.perf_counter() - t0, time.thread_time() - cpu0)
        if self.hops is not None:
            self.hops.mark("publish", fr.sensor_id, fr.seq, fr.t, wall)
        if keep and len(fr.track_ids):
            self.fused += 1
        self.last_views = {"t": fr.t, "cameras": len(views)}

    def status_extra(self) -> dict:
        cams = sorted(self.alive_cameras())
        late = [c for c in self.late_cameras() if c in cams]
        return {"pending": self.views.pending, "fused": self.fused, "cameras": cams,
                "camera_lag_ms": {c: round(1e3 * self.views.lag(c), 1) for c in cams},
                "camera_matching_delay_ms": {c: round(1e3 * self.matching_delay(c), 1) for c in cams},
                "camera_matching_floor_ms": {c: round(1e3 * self.matching_delay_floor(c), 1) for c in cams},
                "cameras_late": late,
                "last": self.last_views, "views": {c: dict(n) for c, n in sorted(self.view_counts.items())},
                **(self.shards.status() if self.shards is not None else {}),
                "cameras_shed": list(self.cameras_shed),
                "degraded": (([f"cameras not waited for (even their fast estimates matched later than the wait): {', '.join(late)}"] if late else [])
                             + (self.shedder.describe() if self.shedder is not None else [])
                             + ([f"cameras not fused (shed): {', '.join(self.cameras_shed)}"] if self.cameras_shed
                                else [])
                             + (self.thinner.describe() if self.thinner is not None else [])),
                "shed_level": self.shedder.level if self.shedder is not None else 0,
                "frames_by_shed_level": {str(k): n for k, n in sorted(self.frames_by_level.items())},
                # the shedder's step-down evidence: CPU ms per frame by level, level changes
                "shed_cpu_ms_by_level": ({str(k): round(1e3 * v, 1) for k, v in sorted(self.shedder.cpu_s.items())}
                                         if self.shedder is not None else {}),
                "shed_transitions": self.shedder.transitions if self.shedder is not None else 0,
                **(self.thinner.status() if self.thinner is not None else {}),
                "lidar_seq_gaps": dict(self.seq_gaps.missing),
                # the cameras' front/back test of the LiDAR persons (freecap_core.camera_facing): its counters, among
                # them the person-frames that came with the LiDAR stage's facing evidence (lidar_prior)
                "camera_facing": dict(getattr(getattr(self.fuser, "camera_facing", None), "stats", None) or {})}


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_bus_arguments(p)
    p.add_argument("--wait-ms", type=float, default=60.0, help="longest wait for cameras per LiDAR frame (ms)")
    p.add_argument("--max-dt-ms", type=float, default=50.0, help="largest LiDAR-time gap of a usable camera view (ms)")
    p.add_argument("--max-pending", type=int, default=32, help="LiDAR frames allowed to wait for cameras")
    p.add_argument("--settle-s", type=float, default=SETTLE_S,
                   help="a camera gets the --wait-ms matching allowance after this long of usable estimates (s; "
                        "its early refits block)")
    p.add_argument("--max-camera-lag-ms", type=float, default=1e3 * MAX_CAMERA_LAG_S,
                   help="longest source lag of a late camera (a phone) a LiDAR frame waits for, beyond --wait-ms "
                        "(ms; 0: none)")
    p.add_argument("--lidar-queue", type=int, default=16,
                   help="LiDAR frames queued when fusion falls behind (oldest dropped beyond: bounds latency)")
    p.add_argument("--no-shedding", action="store_true",
                   help="never shed camera work under overload (LiDAR frames are dropped instead)")
    p.add_argument("--recover-frames", type=int, default=RECOVER_FRAMES,
                   help="LiDAR frames fused without backlog before shedding one level less when the measured cost "
                        "gives no evidence (a level never run; a step down taken back doubles it)")
    p.add_argument("--shard", type=parse_shard, default=None, metavar="i/n",
                   help="fuse only the persons this shard owns among the live fuser shards (default: all)")


def main(args) -> int:
    return FuserService(bus_config_from_args(args), wait_s=args.wait_ms / 1e3, max_dt_s=args.max_dt_ms / 1e3,
                        max_pending=args.max_pending, lidar_queue=args.lidar_queue,
                        settle_s=args.settle_s, max_camera_lag_s=args.max_camera_lag_ms / 1e3, shard=args.shard,
                        shedding=not args.no_shedding, recover_frames=args.recover_frames).run()
