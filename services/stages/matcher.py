"""``freecap run matcher``: one :class:`freecap_core.matching.CameraMatcher` per live camera.

Subscribes ``keys.lidar_persons`` (FIFO, every frame reaches every matcher: ``add_lidar``) and
``keys.camera_keypoints`` (a FIFO of ``--camera-queue`` frames per camera, default 4: a matcher that
falls behind by more skips that camera's oldest frames and counts them as dropped), publishes each :class:`CameraEstimate` on
``keys.camera_estimate(site, camera)``.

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
import sys
import threading
import time
import zlib
from collections.abc import Callable

from freecap_core.frames import CameraKeypoints, LidarPersons

from ..bus import keys, schema
from ..bus.inbox import Item
from ..bus.service import Service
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
                 factory: Callable[[str], object] = default_matcher_factory, camera_queue: int = 4):
        super().__init__(bus)
        self.shard = shard
        self.camera_queue = camera_queue
        self.factory = factory
        self.matchers: dict[str, object] = collections.OrderedDict()  # least recently fed first
        self.fed_wall: dict[str, float] = {}
        self._starve_prev: dict[str, tuple[int, int]] = {}
        self._shed_prev = 0
        #: cameras whose last token ended (their frames still in flight are ignored until a new token)
        self._left: collections.OrderedDict[str, float] = collections.OrderedDict()
        self.alive: dict[str, set[str]] = collections.defaultdict(set)
        self.history: collections.deque = collections.deque()
        self.last_estimate: dict[str, dict] = {}
        self._gone: collections.deque = collections.deque()  # cameras to drop (filled by liveliness callbacks)
        self._alive_lock = threading.Lock()

    def mine(self, camera_id: str) -> bool:
        return shard_of(camera_id, self.shard[1]) == self.shard[0]

    def setup(self) -> None:
        self.lane("lidar", policy="fifo", maxlen=256, priority=0)
        self.lane("camera", policy="keyed", maxlen=self.camera_queue, priority=1)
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
        self.last_estimate.pop(cam, None)
        self.fed_wall.pop(cam, None)
        self.counters.forget(f"camera/{cam}", into=LEFT_CAMERAS)
        if had:
            self.log.info("camera %s: matcher dropped (%s)", cam, why)

    def tick(self) -> None:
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
            d = snap["dropped"].get(src, 0)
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
        t0, wall0 = time.perf_counter(), time.time()
        est = self._matcher(fr.camera_id).process(fr)
        self.latency.add(time.perf_counter() - t0)
        payload = schema.encode(est)
        wall1 = time.time()
        self.publish(keys.camera_estimate(self.site, fr.camera_id), payload)
        if self.hops is not None:
            for event, wall in (("recv", item.t_recv), ("start", wall0), ("publish", wall1)):
                self.hops.mark(event, fr.camera_id, fr.seq, est.t_lidar, wall)
        self.last_estimate[fr.camera_id] = {
            "t": est.t, "t_lidar": est.t_lidar, "status": est.status, "matches": int(len(est.matches)),
            "confidence": float(est.match_confidence.mean()) if len(est.match_confidence) else 0.0,
            "clock_offset_s": est.clock_offset_s, "reproj_err_px": est.reproj_err_px, "inliers": est.inliers,
        }

    def shed(self) -> int:
        """Camera frames of this shard dropped (shed: more than matching can take) since the previous call."""
        d = sum(n for src, n in self.counters.snapshot()["dropped"].items() if src.startswith("camera/"))
        prev, self._shed_prev = self._shed_prev, d
        return max(0, d - prev)

    def status_extra(self) -> dict:
        shed = self.shed()
        return {"shard": list(self.shard), "cameras": sorted(self.matchers), "estimates": dict(self.last_estimate),
                "starved": self.starved(), "degraded": [f"camera frames shed: {shed}"] if shed else []}


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_bus_arguments(p)
    p.add_argument("--shard", type=parse_shard, default=(0, 1), metavar="i/n",
                   help="handle only the cameras of shard i out of n (default 0/1: all)")
    p.add_argument("--camera-queue", type=int, default=4,
                   help="frames queued per camera when matching falls behind (oldest dropped beyond)")
    p.add_argument("--matching-config", default=None, metavar="FILE",
                   help="matcher tuning, TOML or JSON (tables as in docs/matching.md; default: the built-in config)")


def main(args) -> int:
    factory = default_matcher_factory
    if getattr(args, "matching_config", None):
        from freecap_core.matching import ConfigError, load_matching_config

        try:
            factory = matcher_factory(load_matching_config(args.matching_config))
        except ConfigError as exc:
            print(f"freecap run matcher: {exc}", file=sys.stderr)
            return 2
    return MatcherService(bus_config_from_args(args), shard=args.shard, camera_queue=args.camera_queue,
                          factory=factory).run()
