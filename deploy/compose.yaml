# FreeCap on several hosts with Zenoh's own router; also runs on one Docker host as is.
#   freecap secrets init --secret deploy/secret && docker compose -f deploy/compose.yaml up
# The router enforces the secret (TLS, a password per role, access control: docs/bus.md); each service
# authenticates as its role (--user).
# Each service is a separate container joining the router with --connect. To spread them over
# machines, run the router on one host and the services elsewhere with ROUTER=tcp/<router-host>:7447.
x-freecap: &freecap
  image: freecap:latest          # build: docker build -t freecap .  (pip install . in python:3.11-slim)
  restart: unless-stopped
  depends_on: [router]
  environment:
    ROUTER: ${ROUTER:-tls/router:7447}
    SITE: ${SITE:-default}
    FREECAP_SECRET: /etc/freecap/secret
  volumes: ["./secret:/etc/freecap/secret:ro"]

services:
  router:
    image: eclipse/zenoh:1.10.2    # the version FreeCap is tested with (the ACL needs >= 1.1)
    command: ["-c", "/etc/zenoh/zenoh-router.json5"]
    volumes: ["./zenoh-router.json5:/etc/zenoh/zenoh-router.json5:ro", "./secret:/etc/freecap/secret:ro"]
    ports: ["7447:7447"]

  lidar-ingest:
    <<: *freecap
    command: sh -c 'freecap run lidar-ingest --connect $$ROUTER --site $$SITE --user lidar --scene mixed5 --loop --epoch $$(date +%s)'
  camera-ingest:
    <<: *freecap
    command: sh -c 'freecap run camera-ingest --connect $$ROUTER --site $$SITE --user camera --scene mixed5 --loop --epoch $$(date +%s)'
  matcher-0:
    <<: *freecap
    command: sh -c 'freecap run matcher --connect $$ROUTER --site $$SITE --user matcher --shard 0/2'
  matcher-1:
    <<: *freecap
    command: sh -c 'freecap run matcher --connect $$ROUTER --site $$SITE --user matcher --shard 1/2'
  fuser:
    <<: *freecap
    command: sh -c 'freecap run fuser --connect $$ROUTER --site $$SITE --user fuser'
  solver:
    <<: *freecap
    command: sh -c 'freecap run solver --connect $$ROUTER --site $$SITE --user solver'
  gateway:
    <<: *freecap
    command: sh -c 'freecap run gateway --connect $$ROUTER --site $$SITE --user gateway --host 0.0.0.0 --port 8000'
    ports: ["8000:8000"]
