"""Who may put and subscribe what on a secured bus: the roles and the router's Zenoh ``access_control`` map.

Each credential of :mod:`services.bus.secrets` is a role (its Zenoh ``usrpwd`` user name). The router denies
everything by default and allows, per role, only the keys below (``P`` = ``freecap/<site>``):

| role | puts | subscribes | liveliness tokens |
|---|---|---|---|
| ``lidar`` | ``P/lidar/*/points``, ``P/lidar/*/persons`` | — | ``alive/lidar/**`` |
| ``camera`` | ``P/camera/*/keypoints`` | — | ``alive/camera/**`` |
| ``camera-<id>`` | ``P/camera/<id>/keypoints`` only | — | ``alive/camera/<id>/*`` |
| ``matcher`` | ``P/camera/*/estimate`` | LiDAR persons, camera keypoints | — |
| ``fuser`` | ``P/fused/joints`` | LiDAR persons, camera keypoints and estimates | — |
| ``fuser`` (shards) | | | ``alive/shard/fuser-*/*`` |
| ``solver`` | ``P/results/smpl`` (the only role that may), ``P/shards/smpl``; serves ``P/outbox/results/*`` | ``P/fused/joints``, LiDAR persons and ``P/shards/smpl`` (the merger) | ``alive/shard/solver-*/*`` |
| ``gateway`` | — (queries ``P/outbox/results/*``: accepted results it missed) | ``P/**`` | — |
| ``observer`` | — | ``P/**`` (``freecap record``, a supervisor joining a router, the outputs ``vmc-out`` and ``rerun-out``, tools) | — |
| ``router`` | ``P/**`` | ``P/**`` | ``P/alive/**`` (another router of the site relaying its clients: ``freecap router --connect``) |

A router checks its own clients' roles as they enter; between the site's routers (role ``router``) every
message of the site passes both ways, as a router forwards what its clients may send. A router that connects
to another knows it by the site's router certificate (TLS common name :func:`~services.bus.secrets.router_common_name`:
router links are ``tls/``), the one it connects to knows it by the ``router`` password. Every role except
``camera-<id>`` also puts its own status (``P/status/<its services>/*``),
declares ``alive/service/<its services>/*`` and may watch every liveliness token of the site. A connection
without a valid user/password is refused by the router; a role's put outside its keys is dropped by the
router and reaches no one.
"""

from __future__ import annotations

from . import keys
from .secrets import router_common_name

#: The services that run under each role (their status and ``alive/service`` keys).
ROLE_SERVICES = {"lidar": ("lidar-ingest",), "camera": ("camera-ingest", "camera-live"), "matcher": ("matcher",),
                 "fuser": ("fuser",), "solver": ("solver", "merger"), "gateway": ("gateway",), "observer": ("supervisor", "recorder", "vmc-out", "rerun-out"),
                 "router": ("router",)}

#: Every message kind a router link carries (the ``router`` role's rules allow them all, both ways).
ALL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "reply", "declare_queryable", "liveliness_token",
                "liveliness_query", "declare_liveliness_subscriber")


def role_access(site: str, role: str) -> dict[str, list[str]]:
    """``{"put", "sub", "token", "watch"}`` key expressions of ``role`` (see the module table)."""
    p = f"{keys.PREFIX}/{keys._check('site', site)}"
    if role.startswith("camera-"):
        cam = keys._check("camera", role[len("camera-"):])
        return {"put": [keys.camera_keypoints(site, cam)], "sub": [], "token": [f"{p}/alive/camera/{cam}/*"],
                "watch": [], "serve": [], "fetch": []}
    if role not in ROLE_SERVICES:
        raise ValueError(f"unknown role {role!r}")
    put = {"lidar": [keys.lidar_points(site), keys.lidar_persons(site)], "camera": [keys.camera_keypoints(site)],
           "matcher": [keys.camera_estimate(site)], "fuser": [keys.fused_joints(site)],
           "solver": [keys.smpl_results(site), keys.smpl_shard_results(site)]}.get(role, [])
    sub = {"matcher": [keys.lidar_persons(site), keys.camera_keypoints(site)],
           "fuser": [keys.lidar_persons(site), keys.camera_keypoints(site), keys.camera_estimate(site)],
           "solver": [keys.fused_joints(site), keys.lidar_persons(site), keys.smpl_shard_results(site)], "gateway": [keys.all_site(site)],
           "observer": [keys.all_site(site)]}.get(role, [])
    if role == "router":
        return {"put": [keys.all_site(site)], "sub": [keys.all_site(site)], "token": [f"{p}/alive/**"],
                "watch": [f"{p}/alive/**"], "serve": [], "fetch": []}
    token = {"lidar": [f"{p}/alive/lidar/**"], "camera": [f"{p}/alive/camera/**"],
             "fuser": [f"{p}/alive/shard/fuser-$*/*"], "solver": [f"{p}/alive/shard/solver-$*/*"]}.get(role, [])
    serve = [keys.results_outbox(site)] if role == "solver" else []
    fetch = [keys.results_outbox(site)] if role == "gateway" else []
    services = ROLE_SERVICES[role]
    put += [keys.status(site, s) for s in services]
    token += [keys.alive(site, "service", s) for s in services]
    watch = [f"{p}/alive/**"]
    return {"put": put, "sub": sub, "token": token, "watch": watch, "serve": serve, "fetch": fetch}


def router_acl(site: str, users: list[str]) -> dict:
    """The Zenoh ``access_control`` map of a router serving ``users`` (role names) on ``site``."""
    rules, subjects, policies = [], [], []
    for user in users:
        a = role_access(site, user)
        rid = user.replace(".", "_")
        mine = []
        if user == "router":  # another router of the site: everything of the site, both ways
            rules.append({"id": "router-all", "messages": list(ALL_MESSAGES), "flows": ["ingress", "egress"],
                          "permission": "allow", "key_exprs": [keys.all_site(site)]})
            # the listening side knows a router by its password, the connecting side by its TLS certificate
            subjects += [{"id": "user-router", "usernames": ["router"]},
                         {"id": "cert-router", "cert_common_names": [router_common_name(site)]}]
            policies.append({"id": "policy-router", "rules": ["router-all"], "subjects": ["user-router", "cert-router"]})
            continue

        def rule(suffix, messages, flows, exprs, _rid=rid, _mine=mine):
            if exprs:
                rules.append({"id": f"{_rid}-{suffix}", "messages": messages, "flows": flows, "permission": "allow",
                              "key_exprs": sorted(set(exprs))})
                _mine.append(f"{_rid}-{suffix}")

        rule("put", ["put"], ["ingress"], a["put"])
        # a client's publisher sends only while it knows of a matching subscriber: let it see them
        rule("subscribers", ["declare_subscriber"], ["egress"], a["put"])
        rule("sub", ["declare_subscriber"], ["ingress"], a["sub"])
        rule("recv", ["put"], ["egress"], a["sub"])
        # accepted results' outboxes (services.bus.outbox): the producer serves them, the gateway fetches
        rule("serve", ["declare_queryable", "reply"], ["ingress"], a["serve"])
        rule("asked", ["query"], ["egress"], a["serve"])
        rule("fetch", ["query"], ["ingress"], a["fetch"])
        rule("served", ["declare_queryable", "reply"], ["egress"], a["fetch"])
        rule("token", ["liveliness_token"], ["ingress"], a["token"])
        rule("watch", ["declare_liveliness_subscriber", "liveliness_query"], ["ingress"], a["watch"])
        rule("seen", ["liveliness_token", "reply"], ["egress"], a["watch"])
        subjects.append({"id": f"user-{rid}", "usernames": [user]})
        policies.append({"id": f"policy-{rid}", "rules": mine, "subjects": [f"user-{rid}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def router_security(site: str, secret_dir: str, users: list[str]) -> dict:
    """The parts of a router's Zenoh config that enforce the secret in ``secret_dir`` (file names of
    :mod:`services.bus.secrets`): ``{"transport": {"auth", "link": {"tls"}}, "access_control"}``."""
    d = secret_dir.rstrip("/")
    return {"transport": {"auth": {"usrpwd": {"dictionary_file": f"{d}/users.txt"}},
                          "link": {"tls": {"root_ca_certificate": f"{d}/ca.pem", "listen_certificate": f"{d}/router.pem",
                                           "listen_private_key": f"{d}/router.key", "verify_name_on_connect": False}}},
            "access_control": router_acl(site, users)}
