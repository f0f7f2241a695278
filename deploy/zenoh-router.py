"""A Zenoh router inside Python, for hosts without ``zenohd``: ``python deploy/zenoh-router.py [json5]``.

Same configuration as ``zenohd -c deploy/zenoh-router.json5`` (Zenoh's own router, in-process).
"""

import signal
import sys
import threading
from pathlib import Path

import zenoh

cfg = Path(sys.argv[1] if len(sys.argv) > 1 else Path(__file__).with_name("zenoh-router.json5"))
stop = threading.Event()
signal.signal(signal.SIGINT, lambda *_: stop.set())
signal.signal(signal.SIGTERM, lambda *_: stop.set())
with zenoh.open(zenoh.Config.from_json5(cfg.read_text())) as session:
    print(f"zenoh router {session.zid()} up ({cfg})", flush=True)
    stop.wait()
