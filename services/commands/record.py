"""``freecap record DIR``: everything on the bus of a site into a recording (:mod:`services.bus.recorder`).

Every data key of the site is written as it arrives, one stream per key, byte for byte; the LiDAR
time base and the liveliness events go into the manifest's metadata. Ctrl-C (or ``--seconds``) ends
the recording.
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading
import time

from ..bus.recorder import Recorder
from ..bus.session import add_bus_arguments, bus_config_from_args

log = logging.getLogger("freecap.record")


def register(sub) -> None:
    p = sub.add_parser("record", help="record everything on the bus of a site into a recording directory",
                       description=__doc__.strip().splitlines()[0])
    p.add_argument("dir", metavar="DIR", help="recording directory (created)")
    add_bus_arguments(p)
    p.add_argument("--seconds", type=float, default=None, help="stop after this long (default: until Ctrl-C)")
    p.add_argument("--overwrite", action="store_true", help="replace a recording already in DIR")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    rec = Recorder(bus_config_from_args(args), args.dir, overwrite=args.overwrite)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    rec.start()
    log.info("recording site %r into %s", rec.bus.site, args.dir)
    t0 = time.monotonic()
    try:
        while not stop.wait(1.0):
            if args.seconds is not None and time.monotonic() - t0 >= args.seconds:
                break
            log.info("recorded %d frames (%d dropped)", rec.frames, rec.dropped)
    finally:
        rec.close()
    print(f"recorded {rec.frames} frames into {args.dir} ({rec.dropped} dropped)")
    return 0
