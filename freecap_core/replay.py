"""Replay order of recorded streams that does not depend on the cameras' unknown clock offsets.

A recording holds each stream in its own time order, and a camera's frames carry the camera's
own clock (``t_lidar = t + offset``, the offset unknown until the matcher has found it).
Merging the streams by ``t`` therefore hands a camera frame with offset +0.18 s to the matcher
0.18 s of LiDAR time *before* the LiDAR frames it belongs with, and one with a negative offset
late; neither is the order in which a live system received them.

:func:`lookahead_order` instead delays every camera-clock frame by ``lookahead_s``: a camera
frame captured at LiDAR time ``tau = t + offset`` is delivered at LiDAR time ``t + lookahead_s
>= tau`` whenever ``|offset| <= lookahead_s``, i.e. after every LiDAR frame it can belong with,
and at most ``2 * lookahead_s`` after ``tau``. With ``lookahead_s`` at least the matcher's
offset search range (``MatchingConfig.refit.max_offset_s``, 0.3 s) the order is right for every
offset the matcher can find, and it is the same whatever the true offsets are. Consumers that
wait for camera views (the offline pipeline's fusion) must wait ``2 * lookahead_s`` longer
(``PipelineConfig.camera_delay_s``).

Frames on the LiDAR clock (LiDAR sweeps and persons, fused frames, results) keep ``t``; a
:class:`~freecap_core.frames.CameraEstimate` is keyed by its ``t_lidar``. Ties: LiDAR-clock
frames first, then streams in the given order; each stream's own order is kept.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Iterable, Iterator, Mapping

from .errors import FrameError
from .frames import CameraEstimate, CameraKeypoints


def delivery_time(frame, lookahead_s: float) -> float:
    """The LiDAR-clock instant (s) at which :func:`lookahead_order` delivers ``frame``."""
    if isinstance(frame, CameraKeypoints):
        return float(frame.t) + lookahead_s
    if isinstance(frame, CameraEstimate):
        return float(frame.t_lidar)
    return float(frame.t)


def lookahead_order(streams: Mapping[str, Iterable], lookahead_s: float) -> Iterator[tuple[str, object]]:
    """(stream name, frame) of every stream merged by :func:`delivery_time`; see the module docstring.

    streams: name -> frames in that stream's time order (any iterables, read lazily).

    >>> from freecap_core.frames import CameraKeypoints, LidarPersons
    >>> import numpy as np
    >>> lid = [LidarPersons("lidar0", t, k, np.zeros(0, int), np.zeros((0, 24, 3)), np.zeros((0, 24)))
    ...        for k, t in enumerate([0.0, 0.1, 0.2, 0.3])]
    >>> cam = [CameraKeypoints("cam0", 0.05, 0, (640, 480), np.zeros((0, 17, 2)), np.zeros((0, 17)))]
    >>> [(s, round(f.t, 2)) for s, f in lookahead_order({"lidar": lid, "cam": cam}, 0.2)]
    [('lidar', 0.0), ('lidar', 0.1), ('lidar', 0.2), ('cam', 0.05), ('lidar', 0.3)]
    """
    if not lookahead_s >= 0.0:
        raise FrameError(f"lookahead_s: must be >= 0 s, got {lookahead_s!r}")
    # ties (same delivery time, same kind) keep the streams' order: heapq.merge breaks them by input position
    tagged = [zip(itertools.repeat(name), frames) for name, frames in streams.items()]
    yield from heapq.merge(
        *tagged, key=lambda item: (delivery_time(item[1], lookahead_s), isinstance(item[1], CameraKeypoints))
    )


__all__ = ["lookahead_order", "delivery_time"]
