# FreeCap across hosts, one router per host (docs/bus.md, "Several hosts"): the same file on every host, one
# profile per host's part. On each host, with its part of the secret in ./secret (freecap secrets export ...):
#   LiDAR host:    HOST_IP=10.0.0.11 LINK="--connect tcp/10.0.0.13:7447" docker compose -f deploy/compose.hosts.yaml --profile lidar up -d
#   camera host:   HOST_IP=10.0.0.12 LINK="--connect tcp/10.0.0.13:7447" ... --profile camera up -d
#   compute host:  HOST_IP=10.0.0.13 LINK=""                              ... --profile compute up -d
#   gateway host:  HOST_IP=10.0.0.14 LINK="--connect tcp/10.0.0.13:7447" ... --profile gateway up -d
# Host networking: the router listens on the host's address (tls/ off loopback) and its hub on the host's
# loopback, where the services of the host connect. EPOCH (wall s of LiDAR time 0) must be the same on the
# LiDAR and camera hosts for synthetic sources; real sensors need none.
x-freecap: &freecap
  image: freecap:latest          # build: docker build -t freecap .  (pip install . in python:3.11-slim)
  restart: unless-stopped
  network_mode: host
  depends_on: [router]
  environment:
    FREECAP_SECRET: /etc/freecap/secret
    SITE: ${SITE:-default}
    EPOCH: ${EPOCH:-0}
  volumes: ["./secret:/etc/freecap/secret:ro"]

services:
  router:                        # every host, whatever its profile
    <<: *freecap
    depends_on: []
    profiles: [lidar, camera, compute, gateway]
    command: sh -c 'freecap router --site $$SITE --hub tcp/127.0.0.1:7447 --listen tcp/${HOST_IP}:7447 ${LINK}'

  lidar-ingest:
    <<: *freecap
    profiles: [lidar]
    command: sh -c 'freecap run lidar-ingest --site $$SITE --connect tcp/127.0.0.1:7447 --user lidar --scene mixed5 --loop --epoch $$EPOCH'
  camera-ingest:
    <<: *freecap
    profiles: [camera]
    command: sh -c 'freecap run camera-ingest --site $$SITE --connect tcp/127.0.0.1:7447 --user camera --scene mixed5 --loop --epoch $$EPOCH'
  compute:                       # matchers, fuser and solver shards and the merger, supervised
    <<: *freecap
    profiles: [compute]
    command: sh -c 'freecap up --site $$SITE --connect tcp/127.0.0.1:7447 --only matcher,fuser,solver --matchers 2 --fusers 2 --solvers 2'
  gateway:
    <<: *freecap
    profiles: [gateway]
    command: sh -c 'freecap run gateway --site $$SITE --connect tcp/127.0.0.1:7447 --user gateway --host ${HOST_IP} --port 8000'
