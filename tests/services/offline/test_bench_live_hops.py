"""``freecap bench live --hops``: the per-hop breakdown (known marks), and the marks of the real live system."""

from __future__ import annotations

import pytest

from services.bus.hoptrace import load_marks
from services.offline.bench.live import hop_breakdown, run_config


def _marks(epoch: float):
    """One LiDAR frame (t = 1.0) released by its camera, one (t = 2.0) by the fuser's 60-ms timeout."""
    c = epoch + 1.0  # capture wall time of t = 1.0
    m = {
        "lidar-ingest": [("publish", "lidar0", 10, 1.0, c + 0.001), ("publish", "lidar0", 20, 2.0, c + 1.001)],
        "camera-ingest": [("publish", "cam0", 7, 1.017, c + 0.018)],
        "matcher": [("recv", "cam0", 7, 1.017, c + 0.019), ("start", "cam0", 7, 1.017, c + 0.020),
                    ("publish", "cam0", 7, 1.017, c + 0.025)],
        "fuser": [("recv", "lidar0", 10, 1.0, c + 0.002), ("start", "lidar0", 10, 1.0, c + 0.003),
                  ("estimate_recv", "cam0", 7, 1.017, c + 0.026), ("estimate_start", "cam0", 7, 1.017, c + 0.028),
                  ("release", "lidar0", 10, 1.0, c + 0.030), ("publish", "lidar0", 10, 1.0, c + 0.050),
                  ("recv", "lidar0", 20, 2.0, c + 1.002), ("start", "lidar0", 20, 2.0, c + 1.003),
                  ("release", "lidar0", 20, 2.0, c + 1.070), ("wait_settled_passed", "cam0", 20, 2.0, c + 1.070),
                  ("wait_settling_open", "cam1", 20, 2.0, c + 1.070), ("wait_unusable_open", "cam2", 20, 2.0, c + 1.07),
                  ("publish", "lidar0", 20, 2.0, c + 1.090)],
        "solver": [("recv", "fused", 10, 1.0, c + 0.051), ("start", "fused", 10, 1.0, c + 0.052),
                   ("publish", "fused", 10, 1.0, c + 0.062), ("recv", "fused", 20, 2.0, c + 1.091),
                   ("start", "fused", 20, 2.0, c + 1.092), ("publish", "fused", 20, 2.0, c + 1.102)],
    }
    return m, {1.0: c + 0.064, 2.0: c + 1.104}


def test_hops_of_known_marks_add_up_to_the_latency():
    marks, results = _marks(epoch=1000.0)
    out = hop_breakdown(marks, results, epoch=1000.0, t0=0.0, wait_s=0.06)
    assert out["frames"] == 2 and out["released"] == {"cameras": 1, "timeout": 1, "no_wait": 0}
    lid = out["lidar"]
    # medians of the two frames (ms): they differ only in the camera wait (27 and 67 ms) and what follows it
    assert lid["ingest"][0] == pytest.approx(1.0, abs=0.05)
    assert lid["camera_wait"][0] == pytest.approx((27 + 67) / 2, abs=0.05)
    assert lid["fuse"][0] == pytest.approx(20.0, abs=0.05) and lid["solve"][0] == pytest.approx(10.0, abs=0.05)
    assert lid["to_gateway"][0] == pytest.approx(2.0, abs=0.05)
    assert lid["total"][0] == pytest.approx((64 + 104) / 2, abs=0.05)
    assert "merge" not in lid  # no shards, no merger
    # held for cameras 10 ms or more: the first by cam0 until it passed (none open), the second by settling cam1
    assert out["held"] == {"none": [1, 27.0], "settling": [1, 67.0]}
    # the camera frame the first LiDAR frame waited for: 17 ms after it, then its own hops
    cam = out["camera"]
    expect = {"phase": 17, "ingest": 1, "to_matcher": 1, "matcher_queue": 1, "match": 5, "to_fuser": 1, "fuser_queue": 2}
    assert {k: pytest.approx(v, abs=0.05) for k, v in expect.items()} == {k: v[0] for k, v in cam.items()}


def test_a_frame_dequeued_after_its_wait_counts_as_released_by_the_timeout():
    # the fuser was behind: the frame reached its inbox at +2 ms, was taken at +75 ms and released at once (its wait,
    # which runs from the arrival, was over): a timeout, not "no wait" (before, the release was counted from the dequeue)
    marks, results = _marks(epoch=1000.0)
    c = 1001.0
    marks["lidar-ingest"].append(("publish", "lidar0", 30, 3.0, c + 2.001))
    marks["fuser"] += [("recv", "lidar0", 30, 3.0, c + 2.002), ("start", "lidar0", 30, 3.0, c + 2.075),
                       ("release", "lidar0", 30, 3.0, c + 2.076), ("publish", "lidar0", 30, 3.0, c + 2.090)]
    marks["solver"] += [("recv", "fused", 30, 3.0, c + 2.091), ("start", "fused", 30, 3.0, c + 2.092),
                        ("publish", "fused", 30, 3.0, c + 2.102)]
    out = hop_breakdown(marks, {**results, 3.0: c + 2.104}, epoch=1000.0, t0=0.0, wait_s=0.06)
    assert out["frames"] == 3 and out["released"] == {"cameras": 1, "timeout": 2, "no_wait": 0}


def test_no_marks_no_breakdown():
    assert hop_breakdown({}, {1.0: 5.0}, epoch=0.0, t0=0.0, wait_s=0.06) is None


@pytest.mark.slow
def test_the_live_services_mark_every_hop(tmp_path):
    """Real processes over real Zenoh (the bench's own run): every hop of the path is marked, and the
    CPU per LiDAR frame of each service is split into its threads."""
    row = run_config(scene="single_walker", seconds=6.0, lidar_hz=10.0, camera_fps=30.0, workdir=tmp_path,
                     score=False, hops=True)
    hops = row["hops"]
    assert hops["frames"] == row["results"] > 0
    assert {"ingest", "to_fuser", "fuser_queue", "camera_wait", "fuse", "to_solver", "solver_queue", "solve",
            "to_gateway", "total"} <= set(hops["lidar"])
    assert all(p50 >= 0.0 for p50, _ in hops["lidar"].values()), hops
    assert sum(hops["released"].values()) <= hops["frames"]
    for name in ("fuser", "solver", "matcher"):
        threads = row["cpu_ms_per_lidar_frame_threads"][name]
        assert row["cpu_ms_per_lidar_frame"][name] > 0.0 and threads["main"] > 0.0
        # the threads' sum is the process's CPU (each read a moment apart: within a few ms per frame)
        assert sum(threads.values()) == pytest.approx(row["cpu_ms_per_lidar_frame"][name], abs=3.0)
    assert set(load_marks(tmp_path / "hops")) >= {"lidar-ingest", "camera-ingest", "matcher", "fuser", "solver"}


def test_the_bench_waits_for_results_in_flight_until_they_stop():
    """``drain_results``: a gateway whose result count grows for a while, then stops."""
    import http.server
    import json
    import threading
    import time

    from services.offline.bench.live import drain_results

    t0 = time.time()

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802 (the http.server API)
            n = int(min(time.time() - t0, 1.0) * 20)  # 20 results a second for 1 s, then none
            body = json.dumps({"results_received": n}).encode()
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args):
            pass

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    try:
        n = drain_results(f"http://127.0.0.1:{srv.server_address[1]}", max_s=10.0, quiet_s=0.5, every_s=0.1)
        waited = time.time() - t0
        assert n == 20 and 1.0 < waited < 5.0  # it saw the last results, then stopped half a second later
        t1 = time.time()
        assert drain_results("http://127.0.0.1:9", max_s=1.0, quiet_s=0.3, every_s=0.1) == -1  # no gateway
        assert time.time() - t1 < 5.0
    finally:
        srv.shutdown()
