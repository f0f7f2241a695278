"""The supervisor behind ``freecap up``: every service a separate process, restarted when it crashes.

:func:`system_specs` lists the children of the whole live system (ingestors, matcher shards,
fuser, solver, gateway) with their command lines; :class:`Supervisor` runs any such list.

Each child is ``python -m services.cli run <service> ...`` started with :mod:`subprocess` (a fresh
interpreter: no Zenoh session is ever inherited across a fork). A child that exits while the
system runs is restarted after a back-off that doubles from ``backoff_s`` up to ``max_backoff_s``
and resets once the child has stayed up ``healthy_s``. A child that exits with
:data:`EXIT_CONFIG_ERROR` (2: a bad argument or model file, which a restart cannot fix) is not
restarted: it is marked ``failed``, the reason is logged, and the whole system stops with that
code (``SupervisorConfig.stop_on_config_error``; False keeps the others running). Every exit is
logged and visible in ``/status`` through the supervisor's own status on ``keys.status(site, "supervisor", instance)``
(per child: state, pid, restarts, last exit code and time).

The supervisor's own Zenoh session is opened *first*, so it is the hub the children connect to
(:func:`hub_plan`: the loopback peer mesh's hub, or, with ``--listen``, the one Zenoh router of the
system, listening for other hosts, with every child its client; secured off loopback); it also prints a progress line every ``progress_s`` (people tracked, cameras alive,
results per second, and how many source errors a service reports: a camera or LiDAR that could not
be opened, a missing model; the messages are in its status and in ``source_errors`` of the
supervisor's own status). SIGINT/SIGTERM stop everything: children get SIGTERM, then SIGKILL after
``stop_timeout_s``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field, replace

import msgpack

from .bus import keys, schema
from .bus.service import jsonable
from .bus.session import (
    BusConfig,
    bus_argv,
    declare_alive,
    is_loopback_endpoint,
    new_instance_id,
    open_session,
    parse_alive,
)
from .sources.replay import GateWaiters, open_start_gate

log = logging.getLogger("freecap.supervisor")

#: Exit code of a service that cannot start with its arguments (argparse's code; the solver's bad
#: ``--smpl-model``): restarting it would fail the same way.
EXIT_CONFIG_ERROR = 2


@dataclass(frozen=True)
class ChildSpec:
    """One supervised process: ``name`` (unique), ``argv`` after ``python -m <module...>``; ``prefix``: a command
    that runs it elsewhere (``("ip", "netns", "exec", NS)``: on another namespaced host; it must exec, so the
    supervisor's pid is the service's)."""

    name: str
    argv: tuple[str, ...]
    env: tuple[tuple[str, str], ...] = ()
    module: tuple[str, ...] = ("services.cli", "run")
    prefix: tuple[str, ...] = ()


# ------------------------------------------------------------ the bus of the live system
#: The bus role (credential, :mod:`services.bus.acl`) of each child, by the child's name up to a ``-<n>``.
CHILD_ROLES = {"lidar-ingest": "lidar", "camera-ingest": "camera", "camera-live": "camera", "matcher": "matcher",
               "fuser": "fuser", "solver": "solver", "merger": "solver", "gateway": "gateway"}


def child_role(name: str) -> str:
    """The role child ``name`` authenticates as (``matcher-3`` -> ``matcher``)."""
    base = name if name in CHILD_ROLES else name.rsplit("-", 1)[0]
    return CHILD_ROLES.get(base, "observer")


def hub_plan(bus: BusConfig, *, secure: bool | None = None) -> tuple[BusConfig, BusConfig]:
    """``(the supervisor's bus, the children's bus)`` of ``freecap up``.

    - neither ``listen`` nor ``connect``: the loopback peer mesh, the supervisor first (the hub); with
      ``secure=True`` the supervisor is a secured router on ``hub`` instead, as below.
    - ``connect``: everyone is a client of that router (only the supervisor would listen: no one does).
    - ``listen``: the supervisor is the system's one Zenoh router, on ``hub`` (loopback, for the children)
      and the ``listen`` endpoints (for other hosts); every child is its client through ``hub``.

    ``secure`` (default: whenever a ``listen`` endpoint is off loopback) makes the router enforce the
    capture's secret (created if missing: :func:`services.bus.secrets.ensure_secret`): ``tcp/`` listeners off
    loopback become ``tls/``, every link needs a user/password, every child authenticates as its role.
    """
    if bus.connect:
        if not (bus.secret or bus.user or secure):
            return bus, replace(bus, listen=())
        from .bus.secrets import secret_dir

        path = bus.secret or str(secret_dir(bus.site))
        return replace(bus, user=bus.user or "observer", secret=path), replace(bus, listen=(), user=None, secret=path)
    if secure is None:
        secure = any(not is_loopback_endpoint(ep) for ep in bus.listen)
    if not bus.listen and not secure:
        return bus, bus
    router = replace(bus, mode="router")
    if secure:
        from .bus.secrets import ensure_secret

        sec = ensure_secret(bus.site, bus.secret)
        listen = tuple("tls/" + ep.split("/", 1)[1] if ep.startswith("tcp/") and not is_loopback_endpoint(ep) else ep
                       for ep in bus.listen)
        router = replace(router, listen=listen, secret=str(sec.path), user=None)
    children = replace(bus, mode="client", connect=(bus.hub,), listen=(), secret=router.secret, user=None)
    return router, children


# ------------------------------------------------------------ the live system's children
def source_argv(*, scene: str, seed: int, seconds: float, replay: str | None, epoch: float, loop: bool,
                overrides: dict | None = None, epoch_file: str | None = None) -> list[str]:
    """The source options of the replaying ingestors: a scene (or recording) paced on ``epoch``, or on the
    start gate ``epoch_file`` (``--epoch-file``: they wait, once up, for whoever starts them together)."""
    out = ["--epoch-file", str(epoch_file)] if epoch_file else ["--epoch", repr(epoch)]
    out += ["--replay", replay] if replay else ["--scene", scene, "--seed", str(seed), "--seconds", repr(seconds)]
    if loop:
        out.append("--loop")
    for k, v in (overrides or {}).items():
        if v is not None:
            out += [f"--{k.replace('_', '-')}", str(v)]
    return out


def system_specs(bus: BusConfig, *, scene: str = "mixed5", seed: int = 0, seconds: float = 60.0,
                 replay: str | None = None, epoch: float | None = None, loop: bool = True, port: int = 8000,
                 matchers: int = 1, fusers: int = 1, solvers: int = 1, gateway: bool = True, overrides: dict | None = None,
                 fuser_args: tuple[str, ...] = (), cameras: tuple[str, ...] = (), camera_args: tuple[str, ...] = (),
                 synthetic_cameras: bool = True, lidar: str | None = None,
                 lidar_args: tuple[str, ...] = (), matcher_args: tuple[str, ...] = (), vmc: str | None = None,
                 vmc_args: tuple[str, ...] = (), rerun: str | None = None,
                 epoch_file: str | None = None) -> tuple[list[ChildSpec], float]:
    """The children of a full system and the shared LiDAR-time epoch (wall s of LiDAR time 0).

    cameras: real camera specs for one ``camera-live`` child (with ``camera_args``: model options);
    synthetic_cameras: keep the scene's (or recording's) cameras; lidar: a real LiDAR spec replacing
    the synthetic ``lidar-ingest`` source (``lidar_args``: ``--lidar-model`` etc.); matcher_args: extra options of
    every matcher child (``--matching-config FILE``); vmc: ``HOST:PORT`` of a VMC receiver for a ``vmc-out``
    child (``vmc_args``: its options); rerun: a Rerun sink (``spawn``, ``connect [URL]``, ``save FILE.rrd``) for a
    ``rerun-out`` child. epoch_file: the replaying ingestors wait at this start gate instead of a fixed
``epoch`` (:func:`services.sources.replay.open_start_gate`). fusers, solvers: shards of each (``--shard i/n``); with more than one of either,
    the solvers publish partial results and a ``merger`` child makes one result per LiDAR frame.
    """
    epoch = time.time() + 4.0 if epoch is None else epoch  # leave the children time to import and subscribe
    if lidar:  # a real LiDAR's file sweeps are paced on ``epoch``: the synthetic cameras must share it
        epoch_file = None
    src = source_argv(scene=scene, seed=seed, seconds=seconds, replay=replay, epoch=epoch, loop=loop,
                      overrides=overrides, epoch_file=epoch_file)

    def b(name: str) -> list[str]:  # a secured bus: each child authenticates as its own role
        return bus_argv(replace(bus, user=child_role(name)) if bus.secret and not bus.user else bus)

    if lidar:
        lidar_src = ["--epoch", repr(epoch), "--lidar", lidar, *lidar_args] + (["--loop"] if loop else [])
        specs = [ChildSpec("lidar-ingest", ("lidar-ingest", *b("lidar-ingest"), *lidar_src))]
    else:
        specs = [ChildSpec("lidar-ingest", ("lidar-ingest", *b("lidar-ingest"), *src))]
    if synthetic_cameras:
        specs.append(ChildSpec("camera-ingest", ("camera-ingest", *b("camera-ingest"), *src)))
    if cameras:
        cam = [a for c in cameras for a in ("--camera", c)] + (["--loop"] if loop else [])
        specs.append(ChildSpec("camera-live", ("camera-ingest", *b("camera-live"), *cam, *camera_args)))
    for i in range(matchers):
        name = "matcher" if matchers == 1 else f"matcher-{i}"
        specs.append(ChildSpec(name, ("matcher", *b(name), "--shard", f"{i}/{matchers}", *matcher_args)))
    if fusers == 1 and solvers == 1:
        specs += [ChildSpec("fuser", ("fuser", *b("fuser"), *fuser_args)), ChildSpec("solver", ("solver", *b("solver")))]
    else:
        for i in range(fusers):
            name = "fuser" if fusers == 1 else f"fuser-{i}"
            specs.append(ChildSpec(name, ("fuser", *b(name), *fuser_args,
                                          *(("--shard", f"{i}/{fusers}") if fusers > 1 else ()))))
        for i in range(solvers):
            name = "solver" if solvers == 1 else f"solver-{i}"
            specs.append(ChildSpec(name, ("solver", *b(name), "--to-merger",
                                          *(("--shard", f"{i}/{solvers}") if solvers > 1 else ()))))
        specs.append(ChildSpec("merger", ("merger", *b("merger"))))
    if gateway:
        specs.append(ChildSpec("gateway", ("gateway", *b("gateway"), "--port", str(port))))
    if vmc:
        specs.append(ChildSpec("vmc-out", ("vmc-out", *b("vmc-out"), "--to", vmc, *vmc_args)))
    if rerun:
        specs.append(ChildSpec("rerun-out", ("rerun-out", *b("rerun-out"), "--sink", rerun)))
    return specs, epoch


@dataclass
class _Child:
    spec: ChildSpec
    proc: subprocess.Popen | None = None
    state: str = "starting"
    restarts: int = 0
    started: float = 0.0
    next_start: float = 0.0
    backoff: float = 0.0
    exits: list = field(default_factory=list)


@dataclass(frozen=True)
class SupervisorConfig:
    backoff_s: float = 0.5
    max_backoff_s: float = 10.0
    healthy_s: float = 20.0
    stop_timeout_s: float = 5.0
    progress_s: float = 1.0
    python: str = sys.executable
    stop_on_config_error: bool = True
    #: lead of the start gate (s, 0.2-10): once every replaying child waits at its ``--epoch-file``, LiDAR time 0
    #: is this far ahead (the waiting children are up: they need only see the file)
    start_gate_lead_s: float = 1.0


class Supervisor:
    """Start, watch and restart the children; see the module docstring."""

    def __init__(self, specs: list[ChildSpec], bus: BusConfig, config: SupervisorConfig = SupervisorConfig(),
                 *, progress=None):
        names = [s.name for s in specs]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate child names in {names}")
        self.bus, self.config = bus, config
        self.children = {s.name: _Child(s, backoff=config.backoff_s) for s in specs}
        self.instance = new_instance_id()
        self._stop = threading.Event()
        self.session = None
        self.progress = progress if progress is not None else (lambda line: print(line, file=sys.stderr, flush=True))
        self._lock = threading.Lock()
        self._persons = 0
        self._results = 0
        self._cams: dict[str, set] = {}
        self._source_errors: dict[str, list] = {}
        self._subs: list = []
        self.exit_code = 0
        # the start gate of the replaying children (``--epoch-file``): who must wait at it, who does
        gates = {s.argv[s.argv.index("--epoch-file") + 1] for s in specs if "--epoch-file" in s.argv[:-1]}
        if len(gates) > 1:
            raise ValueError(f"children wait at different start gates: {sorted(gates)}")
        self.start_gate: str | None = gates.pop() if gates else None
        self._gate_expected = sum("--epoch-file" in s.argv for s in specs)
        self._gate_waiting = GateWaiters(self.start_gate or "")
        self.start_epoch: float | None = None

    # ------------------------------------------------------------ children
    def _spawn(self, ch: _Child) -> None:
        env = dict(os.environ)
        env.update(dict(ch.spec.env))
        env.setdefault("PYTHONUNBUFFERED", "1")
        env["FREECAP_SUPERVISOR_PID"] = str(os.getpid())  # services.lifeline: the child dies with us
        cmd = [*ch.spec.prefix, self.config.python, "-m", *ch.spec.module, *ch.spec.argv]
        ch.proc = subprocess.Popen(cmd, env=env, stdin=subprocess.DEVNULL)
        ch.started = time.monotonic()
        ch.state = "running"
        log.info("started %s (pid %d)", ch.spec.name, ch.proc.pid)

    def _check(self, ch: _Child, now: float) -> None:
        if ch.state == "running" and ch.proc is not None:
            rc = ch.proc.poll()
            if rc is None:
                if now - ch.started > self.config.healthy_s:
                    ch.backoff = self.config.backoff_s
                return
            ch.exits.append({"code": rc, "wall": time.time(), "uptime_s": now - ch.started})
            del ch.exits[:-10]
            if rc == EXIT_CONFIG_ERROR and not self._stop.is_set():
                ch.state = "failed"
                log.error("%s (pid %d) exited with code %d (a configuration error: see its log above); not "
                          "restarted%s", ch.spec.name, ch.proc.pid, rc,
                          ": stopping the system" if self.config.stop_on_config_error else "")
                if self.config.stop_on_config_error:
                    self.exit_code = EXIT_CONFIG_ERROR
                    self._stop.set()
                return
            ch.state = "backoff"
            ch.next_start = now + ch.backoff
            log.warning("%s (pid %d) exited with code %s after %.1f s; restarting in %.1f s",
                        ch.spec.name, ch.proc.pid, rc, now - ch.started, ch.backoff)
            ch.backoff = min(ch.backoff * 2, self.config.max_backoff_s)
        if ch.state == "backoff" and now >= ch.next_start and not self._stop.is_set():
            ch.restarts += 1
            self._spawn(ch)

    def child_status(self) -> dict:
        out = {}
        for name, ch in self.children.items():
            out[name] = {"state": ch.state, "pid": ch.proc.pid if ch.proc else None, "restarts": ch.restarts,
                         "last_exit": ch.exits[-1] if ch.exits else None, "argv": list(ch.spec.argv)}
        return out

    def add(self, spec: ChildSpec) -> None:
        """Start one more child while the supervisor runs (e.g. the sources once the stages listen)."""
        if spec.name in self.children:
            raise ValueError(f"child {spec.name!r} already supervised")
        ch = _Child(spec, backoff=self.config.backoff_s)
        self._spawn(ch)
        with self._lock:
            self.children = {**self.children, spec.name: ch}

    def pid_of(self, name: str) -> int | None:
        ch = self.children[name]
        return ch.proc.pid if ch.proc and ch.proc.poll() is None else None

    # ------------------------------------------------------------ bus side
    def _open_bus(self) -> None:
        import zenoh

        self.session = open_session(self.bus)
        self._token = declare_alive(self.session, self.bus.site, "service", "supervisor", self.instance)

        def on_results(sample):
            with contextlib.suppress(Exception):
                res = schema.decode(sample.payload.to_bytes())
                with self._lock:
                    self._results += 1
                    self._persons = len(res.persons)

        def on_alive(sample):
            with contextlib.suppress(Exception):
                p = parse_alive(str(sample.key_expr))
                if p and p[0] == "camera":
                    with self._lock:
                        s = self._cams.setdefault(p[1], set())
                        (s.add if sample.kind == zenoh.SampleKind.PUT else s.discard)(p[2])
                        if not s:
                            del self._cams[p[1]]

        def on_status(sample):  # sources that failed to open (a missing model, an unreadable video)
            with contextlib.suppress(Exception):
                st = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
                if self.start_gate:
                    with self._lock:
                        self._gate_waiting.see(st)
                if isinstance(st, dict) and "errors" in st and st.get("service") != "supervisor":
                    with self._lock:
                        self._source_errors[str(st.get("service"))] = [str(e) for e in (st.get("errors") or [])][-5:]

        self._subs = [self.session.declare_subscriber(keys.smpl_results(self.bus.site), on_results),
                      self.session.declare_subscriber(keys.status(self.bus.site), on_status),
                      self.session.liveliness().declare_subscriber(keys.alive(self.bus.site, "camera", "*", "*"),
                                                                    on_alive, history=True)]

    def _publish_status(self) -> None:
        st = {"service": "supervisor", "instance": self.instance, "pid": os.getpid(), "t_wall": time.time(),
              "children": self.child_status(), "counters": {}}
        with self._lock:
            st["source_errors"] = {k: list(v) for k, v in self._source_errors.items() if v}
        with contextlib.suppress(Exception):
            self.session.put(keys.status(self.bus.site, "supervisor", self.instance),
                             msgpack.packb(jsonable(st), use_bin_type=True))

    def progress_line(self, results_per_s: float) -> str:
        with self._lock:
            cams = sorted(c for c, s in self._cams.items() if s)
            persons = self._persons
            errs = {k: len(v) for k, v in self._source_errors.items() if v}
        down = [n for n, ch in self.children.items() if ch.state not in ("running", "failed")]
        failed = [n for n, ch in self.children.items() if ch.state == "failed"]
        return (f"people tracked {persons:2d} | cameras alive {len(cams)} {','.join(cams)} | "
                f"results {results_per_s:4.1f}/s" + (f" | restarting: {','.join(down)}" if down else "")
                + (f" | failed: {','.join(failed)}" if failed else "")
                + (" | source errors: " + ", ".join(f"{k} {n}" for k, n in sorted(errs.items())) + " (see /status)"
                   if errs else ""))

    def _open_start_gate_when_ready(self) -> None:
        """Open the replaying children's start gate once all of them wait at it (each is up and has its
        source open): they then start together from the first frame, however long each took to start."""
        if self.start_gate is None or self.start_epoch is not None:
            return
        with self._lock:
            ready = len(self._gate_waiting) >= self._gate_expected
        if ready:
            self.start_epoch = open_start_gate(self.start_gate, time.time() + self.config.start_gate_lead_s)
            self.progress(f"sources up: replay starts at LiDAR time 0 = {time.strftime('%H:%M:%S', time.localtime(self.start_epoch))}")

    # ------------------------------------------------------------ lifecycle
    def stop(self, *_a) -> None:
        self._stop.set()

    def run(self, *, install_signals: bool = True, until=None) -> int:
        """Run until SIGINT/SIGTERM, :meth:`stop`, or ``until()`` returns True."""
        if install_signals and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, self.stop)
            signal.signal(signal.SIGTERM, self.stop)
        self._open_bus()
        try:
            for ch in self.children.values():
                self._spawn(ch)
            last_prog, last_res = time.monotonic(), 0
            while not self._stop.is_set():
                now = time.monotonic()
                for ch in list(self.children.values()):
                    self._check(ch, now)
                self._open_start_gate_when_ready()
                if now - last_prog >= self.config.progress_s:
                    with self._lock:
                        n = self._results
                    self.progress(self.progress_line((n - last_res) / (now - last_prog)))
                    self._publish_status()
                    last_prog, last_res = now, n
                if until is not None and until():
                    break
                self._stop.wait(0.1)
        finally:
            self.shutdown()
        return self.exit_code

    def shutdown(self) -> None:
        procs = [ch.proc for ch in self.children.values() if ch.proc is not None and ch.proc.poll() is None]
        for p in procs:
            with contextlib.suppress(ProcessLookupError):
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + self.config.stop_timeout_s
        for p in procs:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("pid %d did not stop in %.0f s: killed", p.pid, self.config.stop_timeout_s)
                p.kill()
                p.wait(timeout=5)
        for ch in self.children.values():
            if ch.state != "failed":
                ch.state = "stopped"
        if self.session is not None:
            for s in self._subs:
                with contextlib.suppress(Exception):
                    s.undeclare()
            with contextlib.suppress(Exception):
                self._token.undeclare()
            with contextlib.suppress(Exception):
                self.session.close()
            self.session = None
