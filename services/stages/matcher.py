"""``freecap run matcher``: one :class:`freecap_core.matching.CameraMatcher` per live camera.

Subscribes ``keys.lidar_persons`` (FIFO, every frame reaches every matcher: ``add_lidar``) and
``keys.camera_keypoints`` (a FIFO of ``--camera-queue`` frames per camera, default 4: a matcher that
falls behind by more skips that camera's oldest frames and counts them as dropped), publishes each :class:`CameraEstimate` on
``keys.camera_estimate(site, camera)``.

**Deadlines.** The fuser waits for a camera a bounded time after each LiDAR frame (``--wait-ms``, 60 ms), so an
estimate is worth something to it only while the LiDAR frames its camera frame brackets are still waiting. A
matcher that has fallen behind (a blocking refit, four cameras acquiring at once, a CPU shared with other work)
and works through a camera's FIFO in order publishes estimates that all come after their LiDAR frames went: a full
queue of 4 frames is 133 ms at 30 fps, beyond the wait, and then no view is fused at all. So a camera frame that has
a newer frame of its camera queued behind it and has waited more than ``--camera-stale-ms`` is **shed**: taken out
unmatched, counted ``shed`` for its camera (``/status`` counters; not ``dropped``: the queue had room, the
matcher declined work it could not do in time), and the newer one is matched instead
(:class:`services.bus.inbox.Inbox`, a keyed lane's ``stale_s``). A camera's newest frame is always matched: the
tracker keeps following it, at a lower rate. ``/status`` ``degraded`` says how many were shed since the last status.

**Estimate first, deferred work after.** A matcher call is ``CameraMatcher.estimate`` (the frame's estimate,
published at once) and ``CameraMatcher.finish`` (its deferred work: the slice of a clock / focal refit, 10-40 steps,
about 3-25 ms of CPU at 5-10 people, against 2-10 ms for the estimate). The deferred work runs while no camera frame
waits (:meth:`MatcherService.finish_pending`, from the worker's wake-up at :meth:`next_deadline`), in pieces of
:data:`FINISH_PIECE_STEPS` refit steps; a queued frame, a camera's of any camera or a LiDAR frame, is taken first.
LiDAR frames are added between pieces (the deferred work keeps the LiDAR history its frame saw), and the matcher finishes it before its
camera's next frame, so the work it does, and every estimate, is the same as ``process()`` would give.

**CPU priority.** Matching is the work the live system sheds first (docs/bus.md "Under overload"): the LiDAR path
(fuser, solver, gateway) must keep the LiDAR rate whatever the cameras cost. Shedding stale frames makes the matcher
work-conserving (it always has a newest frame to match), so on a CPU too small for everything it would take an equal
share from the LiDAR path and every result would queue behind it. So the matcher process lowers its own CPU
priority (``--nice``, default :data:`MATCHER_NICE`, before its transport's threads start, which inherit it): the
scheduler gives the LiDAR path the CPU it needs and the matcher what is left, and the matcher turns what it is
left into fewer matched frames, not later ones. On a machine with CPU to spare the priority changes nothing.

Cameras come and go at runtime: a matcher is created on a camera's first valid frame (a token alone
creates nothing), and dropped with the camera's counters when its last token vanishes, or when it has
sent nothing for :data:`IDLE_DROP_S` without a token; at most :data:`MAX_MATCHERS` (the least recently
fed one goes first). A camera whose frames are all dropped is listed in the status (``starved``) and
shown as such by the gateway. Several matcher processes share
the cameras with ``--shard i/n``: process ``i`` handles the cameras whose stable hash (CRC-32 of
the id) is ``i`` modulo ``n``.
"""

from __future__ import annotations

import argparse
import collections
import math
import sys
import threading
import time
import zlib
from collections.abc import Callable

from freecap_core.frames import CameraKeypoints, LidarPersons

from ..bus import keys, schema
from ..bus.inbox import Item
from ..bus.service import TICK_S, Service
from ..bus.session import BusConfig, add_bus_arguments, bus_config_from_args, parse_alive

#: LiDAR frames kept to warm up a matcher created for a newly joined camera, seconds.
LIDAR_HISTORY_S = 2.0
#: A camera without a liveliness token and silent this long is forgotten, seconds.
IDLE_DROP_S = 30.0
#: Matchers kept at most (the least recently fed is dropped beyond).
MAX_MATCHERS = 256
#: the counters' source that keeps the counts of cameras that left (what they sent and had dropped stays counted)
LEFT_CAMERAS = "camera/(left)"
#: A camera whose frames arrived but none was matched for this long is ``starved`` in the status, seconds.
STARVED_S = 3.0
#: A camera frame with a newer one of its camera queued is shed once it has waited this long, s (module docstring).
CAMERA_STALE_S = 0.0
#: Refit steps of a matcher's deferred work done at a time (module docstring "Estimate first"): ~1.5-4 ms of CPU at
#: 5-10 people, so a camera frame that arrives meanwhile waits at most that long for it (the work done, and every
#: estimate, is the same in any pieces)
FINISH_PIECE_STEPS = 5
#: The matcher's niceness (``os.nice`` increment, 0-19; module docstring "CPU priority"): 5 is a CFS weight of 335
#: against the 1024 of a nice-0 process, so a busy fuser or solver gets three quarters of a core it shares with it.
MATCHER_NICE = 5


def shard_of(camera_id: str, n: int) -> int:
    """Stable shard index of a camera (CRC-32, identical in every process and run)."""
    return zlib.crc32(camera_id.encode()) % n


def parse_shard(text: str) -> tuple[int, int]:
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--shard {text!r}: write it as i/n, e.g. 0/2") from None
    if not (n >= 1 and 0 <= i < n):
        raise argparse.ArgumentTypeError(f"--shard {text!r}: need 0 <= i < n")
    return i, n


def default_matcher_factory(camera_id: str):
    from freecap_core.matching import CameraMatcher, MatchingConfig

    return CameraMatcher(camera_id, MatchingConfig())


def matcher_factory(config) -> Callable[[str], object]:
    """A factory of matchers sharing one :class:`freecap_core.matching.MatchingConfig`."""
    from freecap_core.matching import CameraMatcher

    return lambda camera_id: CameraMatcher(camera_id, config)


class MatcherService(Service):
    """Per-camera matching; see the module docstring."""

    name = "matcher"

    def __init__(self, bus: BusConfig, *, shard: tuple[int, int] = (0, 1),
                 factory: Callable[[str], object] = default_matcher_factory, camera_queue: int = 4,
                 camera_stale_s: float | None = CAMERA_STALE_S):
        super().__init__(bus)
        self.shard = shard
        self.camera_queue = camera_queue
        #: a queued camera frame with a newer one behind it is shed after waiting this long (s; None: never)
        self.camera_stale_s = camera_stale_s
        self.factory = factory
        self.matchers: dict[str, object] = collections.OrderedDict()  # least recently fed first
        self.fed_wall: dict[str, float] = {}
        self._starve_prev: dict[str, tuple[int, int]] = {}
        self._shed_prev = (0, 0)
        #: cameras whose last token ended (their frames still in flight are ignored until a new token)
        self._left: collections.OrderedDict[str, float] = collections.OrderedDict()
        self.alive: dict[str, set[str]] = collections.defaultdict(set)
        self.history: collections.deque = collections.deque()
        self.last_estimate: dict[str, dict] = {}
        self._gone: collections.deque = collections.deque()  # cameras to drop (filled by liveliness callbacks)
        self._alive_lock = threading.Lock()
        #: matchers whose last estimate's deferred work (CameraMatcher.finish) is still to do (module docstring)
        self._pending: dict[str, object] = {}
        self._housekeeping_mono = -float("inf")  # monotonic: a system clock stepped back must not stop it

    def mine(self, camera_id: str) -> bool:
        return shard_of(camera_id, self.shard[1]) == self.shard[0]

    def setup(self) -> None:
        self.lane("lidar", policy="fifo", maxlen=256, priority=0)
        self.lane("camera", policy="keyed", maxlen=self.camera_queue, priority=1, stale_s=self.camera_stale_s)
        self.subscribe(keys.lidar_persons(self.site), "lidar")
        self.subscribe(keys.camera_keypoints(self.site), "camera")
        self.subscribe_liveliness(keys.alive(self.site, "camera", "*", "*"), self._on_alive)

    def _on_alive(self, key: str, alive: bool) -> None:  # zenoh thread: record only
        p = parse_alive(key)
        if p is None:
            return
        _, cam, inst = p
        with self._alive_lock:
            if alive:
                self.alive[cam].add(inst)
                self._left.pop(cam, None)
            else:
                self.alive[cam].discard(inst)
                if not self.alive[cam]:
                    del self.alive[cam]
                    self._gone.append(cam)

    def _matcher(self, cam: str):
        m = self.matchers.get(cam)
        if m is None:
            while len(self.matchers) >= MAX_MATCHERS:
                self._forget(next(iter(self.matchers)), "too many cameras: least recently fed dropped")
            m = self.matchers[cam] = self.factory(cam)
            for fr in self.history:  # warm up on recent LiDAR frames
                m.add_lidar(fr)
            self.log.info("matcher for camera %s created", cam)
        else:
            self.matchers.move_to_end(cam)
        self.fed_wall[cam] = time.time()
        return m

    def _forget(self, cam: str, why: str) -> None:
        had = self.matchers.pop(cam, None) is not None
        self._pending.pop(cam, None)  # its deferred work goes with it
        self.last_estimate.pop(cam, None)
        self.fed_wall.pop(cam, None)
        self.counters.forget(f"camera/{cam}", into=LEFT_CAMERAS)
        if had:
            self.log.info("camera %s: matcher dropped (%s)", cam, why)

    def next_deadline(self) -> float | None:
        """Now, while a matcher has deferred work to do (:meth:`finish_pending`), else None."""
        return time.time() if self._pending else None

    def finish_pending(self) -> int:
        """The matchers' deferred work (``CameraMatcher.finish``: a refit's slice), in pieces of
        :data:`FINISH_PIECE_STEPS` refit steps, while no frame waits; a camera or LiDAR frame that waits is taken first
        (the worker calls this again after it) -> matchers finished."""
        done = 0
        while self._pending and not any(self.inbox.sizes().values()):
            cam = next(iter(self._pending))
            if self._pending[cam].finish(FINISH_PIECE_STEPS):
                del self._pending[cam]
                done += 1
        return done

    def tick(self) -> None:
        self.finish_pending()
        now_mono = time.monotonic()
        if now_mono - self._housekeeping_mono < TICK_S:
            return
        self._housekeeping_mono = now_mono
        with self._alive_lock:
            gone, self._gone = list(self._gone), collections.deque()
            live = set(self.alive)
        now = time.time()
        for cam in gone:
            if cam not in live:
                with self._alive_lock:
                    self._left[cam] = now
                    while len(self._left) > 4096:
                        self._left.popitem(last=False)
                self._forget(cam, "left")
        with self._alive_lock:
            left = set(self._left)
        for src in self.counters.sources():  # frames that were still in flight when it left
            if src.startswith("camera/") and src[len("camera/"):] in left:
                self.counters.forget(src, into=LEFT_CAMERAS)
        for cam in [c for c, t in self.fed_wall.items() if now - t > IDLE_DROP_S and c not in live]:
            self._forget(cam, f"silent for {IDLE_DROP_S:.0f} s without a token")

    def starved(self) -> list[str]:
        """Cameras of this shard whose frames keep arriving (since the previous call) and are dropped,
        none matched for :data:`STARVED_S` s."""
        now = time.time()
        snap = self.counters.snapshot()
        prev, self._starve_prev = self._starve_prev, {}
        out = []
        for src, n in snap["in"].items():
            if not src.startswith("camera/"):
                continue
            cam = src[len("camera/"):]
            if not self.mine(cam):
                continue
            d = snap["dropped"].get(src, 0) + snap["shed"].get(src, 0)
            self._starve_prev[src] = (n, d)
            n0, d0 = prev.get(src, (0, 0))
            if n > n0 and d > d0 and now - self.fed_wall.get(cam, 0.0) > STARVED_S:
                out.append(cam)
        return sorted(out)

    def handle(self, item: Item) -> None:
        if item.lane == "lidar":
            fr = self.decode(item, LidarPersons)
            if fr is None:
                return
            self.history.append(fr)
            while self.history and self.history[0].t < fr.t - LIDAR_HISTORY_S:
                self.history.popleft()
            for m in self.matchers.values():
                m.add_lidar(fr)
            return
        cam = keys.parse(item.key)["sensor"]
        if not self.mine(cam):
            return
        with self._alive_lock:
            if cam in self._left:  # it left: what it sent before is no reason to bring it back
                return
        fr = self.decode(item, CameraKeypoints)
        if fr is None:
            return
        t0, wall0, cpu0 = time.perf_counter(), time.time(), time.thread_time()
        matcher = self._matcher(fr.camera_id)
        # the estimate first, its deferred work (a refit's slice) after the publish (finish_pending); a matcher without
        # that split (a test double) does all in process()
        est = matcher.estimate(fr) if hasattr(matcher, "estimate") else matcher.process(fr)
        cpu_s = time.thread_time() - cpu0  # this worker thread's CPU for the match (the wall above includes waits)
        self.latency.add(time.perf_counter() - t0)
        payload = schema.encode(est)
        wall1 = time.time()
        self.publish(keys.camera_estimate(self.site, fr.camera_id), payload)
        if getattr(matcher, "pending", False):
            self._pending[fr.camera_id] = matcher
        if self.hops is not None:
            # ``cpu``: ``start`` + the match's thread CPU (s), so cpu - start is its CPU and publish - start its wall
            # (a loaded machine, or the matcher's lower priority, shows as the difference; issue 20)
            for event, wall in (("recv", item.t_recv), ("start", wall0), ("publish", wall1), ("cpu", wall0 + cpu_s)):
                self.hops.mark(event, fr.camera_id, fr.seq, est.t_lidar, wall)
        self.last_estimate[fr.camera_id] = {
            "t": est.t, "t_lidar": est.t_lidar, "status": est.status, "matches": int(len(est.matches)),
            "confidence": float(est.match_confidence.mean()) if len(est.match_confidence) else 0.0,
            "clock_offset_s": est.clock_offset_s, "reproj_err_px": est.reproj_err_px, "inliers": est.inliers,
        }

    def shed(self) -> tuple[int, int]:
        """Camera frames of this shard not matched since the previous call (more than matching can take):
        ``(shed, dropped)``, shed as stale (a newer frame of the camera was queued: module docstring) and dropped
        from a full queue."""
        snap = self.counters.snapshot()
        now = tuple(sum(n for src, n in snap[kind].items() if src.startswith("camera/")) for kind in ("shed", "dropped"))
        prev, self._shed_prev = self._shed_prev, now
        return max(0, now[0] - prev[0]), max(0, now[1] - prev[1])

    def status_extra(self) -> dict:
        shed, dropped = self.shed()
        degraded = ([f"camera frames shed: {shed} (stale: a newer frame of the camera was queued)"] if shed else []) \
            + ([f"camera frames dropped: {dropped} (camera queue full)"] if dropped else [])
        return {"shard": list(self.shard), "cameras": sorted(self.matchers), "estimates": dict(self.last_estimate),
                "starved": self.starved(), "degraded": degraded}


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_bus_arguments(p)
    p.add_argument("--shard", type=parse_shard, default=(0, 1), metavar="i/n",
                   help="handle only the cameras of shard i out of n (default 0/1: all)")
    p.add_argument("--camera-queue", type=int, default=4,
                   help="frames queued per camera when matching falls behind (oldest dropped beyond; with the "
                        "default --camera-stale-ms 0 every queued frame but the newest is shed first)")
    p.add_argument("--camera-stale-ms", type=float, default=1e3 * CAMERA_STALE_S,
                   help="a queued camera frame with a newer frame of its camera behind it is shed (not matched, "
                        "counted) once it has waited this long (ms, >= 0; negative: never): its estimate would come "
                        "after the fuser's wait for it (default %(default)g)")
    p.add_argument("--nice", type=int, default=MATCHER_NICE,
                   help="lower this process's CPU priority by this much (0-19; 0: as started): the LiDAR path goes "
                        "first, the matcher matches with what CPU is left (default %(default)d)")
    p.add_argument("--matching-config", default=None, metavar="FILE",
                   help="matcher tuning, TOML or JSON (tables as in docs/matching.md; default: the built-in config)")


def lower_priority(increment: int) -> int:
    """Lower this process's CPU priority by ``increment`` (0-19; ``os.nice``) and return the niceness it now has.
    On Linux a thread's niceness is its own, inherited from the thread that starts it: the threads already running
    (a BLAS pool started at import) are set one by one (``/proc/self/task``), and the ones started later (Zenoh's,
    once the session opens) inherit it. A platform without ``os.nice`` or a refused change keeps it as it is."""
    import os

    if not 0 <= increment <= 19:
        raise ValueError(f"--nice {increment}: need 0 to 19")
    try:
        nice = os.nice(increment)
    except (AttributeError, OSError):
        return 0
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = []
    for tid in tids:
        if tid != threading.get_native_id():
            try:
                os.setpriority(os.PRIO_PROCESS, tid, nice)
            except OSError:  # a thread that ended meanwhile, or a refused change: it keeps its priority
                pass
    return nice


def main(args) -> int:
    try:
        lower_priority(int(getattr(args, "nice", MATCHER_NICE)))
    except ValueError as exc:
        print(f"freecap run matcher: {exc}", file=sys.stderr)
        return 2
    factory = default_matcher_factory
    if getattr(args, "matching_config", None):
        from freecap_core.matching import ConfigError, load_matching_config

        try:
            factory = matcher_factory(load_matching_config(args.matching_config))
        except ConfigError as exc:
            print(f"freecap run matcher: {exc}", file=sys.stderr)
            return 2
    stale = float(getattr(args, "camera_stale_ms", 1e3 * CAMERA_STALE_S))
    if not math.isfinite(stale):
        print(f"freecap run matcher: --camera-stale-ms must be a number of ms (>= 0, or negative: never), got {stale}",
              file=sys.stderr)
        return 2
    return MatcherService(bus_config_from_args(args), shard=args.shard, camera_queue=args.camera_queue,
                          camera_stale_s=None if stale < 0 else stale / 1e3, factory=factory).run()
