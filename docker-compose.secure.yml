# The six-room reference building as containers, secured: mutual TLS to the router and the
# router's access-control list (deny by default) from `dmpc security init`. Every process is a
# client of the router and proves its identity with its own certificate; each container gets only
# the CA certificate and its own certificate, key and config (read-only), never another's key.
#
# Run once by hand on podman 4.3 with podman-compose 1.0.3 (see docker-compose.yml and
# .ci/containers.sh), unmodified, for its full day: 96 steps in about 3 min, every container exit
# status 0, no denial in the router's log. Not part of any test run: tests/test_security.py checks
# this file against the CLI and the files `dmpc security init` writes.
#
# 1. once, the certificates and configs (the router certificate names the service `router`; the
#    configs name the files by their path in the containers, /secure; add --router-host <docker
#    host> for agents on other machines):
#      docker compose -f docker-compose.secure.yml build
#      mkdir -p secure       # podman does not make a missing bind-mount source, docker makes it
#      docker run --rm -v "$PWD/secure:/secure" dmpc:latest \
#          security init six_rooms --out /secure --router-host router --run-id compose
# 2. the run (not `up --abort-on-container-exit`: see docker-compose.yml):
#      docker compose -f docker-compose.secure.yml up -d
#      docker wait "$(docker compose -f docker-compose.secure.yml ps -q coordinator)"
#      docker compose -f docker-compose.secure.yml down
#      # results in ./runs/six_rooms-secure
#    with podman: podman-compose -f docker-compose.secure.yml up -d; podman wait
#    <project>_coordinator_1; podman-compose -f docker-compose.secure.yml down
#
# The ACL names the prefix dmpc/six_rooms/compose: every process runs with --run-id compose (the
# --run-id given to init). ./secure/ca.key is needed by no container: keep it off the machines.

x-agent: &agent
  build: .
  image: dmpc:latest
  environment:
    PYTHONUNBUFFERED: "1"
  depends_on:
    - router
  restart: "no"

services:
  router:
    build: .
    image: dmpc:latest
    command: ["router", "--config", "/secure/router.json5"]
    environment:
      PYTHONUNBUFFERED: "1"
    ports:
      - "7447:7447"
    volumes:
      - ./secure/ca.pem:/secure/ca.pem:ro
      - ./secure/router.pem:/secure/router.pem:ro
      - ./secure/router.key:/secure/router.key:ro
      - ./secure/router.json5:/secure/router.json5:ro

  coordinator:
    <<: *agent
    command: ["coordinator", "six_rooms", "--config", "/secure/coordinator.json5", "--run-id", "compose",
              "--days", "1", "--out", "/runs/six_rooms-secure"]
    volumes:
      - ./runs:/runs
      - ./secure/ca.pem:/secure/ca.pem:ro
      - ./secure/coordinator.pem:/secure/coordinator.pem:ro
      - ./secure/coordinator.key:/secure/coordinator.key:ro
      - ./secure/coordinator.json5:/secure/coordinator.json5:ro

  plant:
    <<: *agent
    command: ["plant", "six_rooms", "--config", "/secure/plant.json5", "--run-id", "compose", "--days", "1"]
    volumes:
      - ./secure/ca.pem:/secure/ca.pem:ro
      - ./secure/plant.pem:/secure/plant.pem:ro
      - ./secure/plant.key:/secure/plant.key:ro
      - ./secure/plant.json5:/secure/plant.json5:ro

  room1:
    <<: *agent
    command: ["zone", "six_rooms", "--zone", "room1", "--config", "/secure/room1.json5", "--run-id", "compose"]
    volumes:
      - ./secure/ca.pem:/secure/ca.pem:ro
      - ./secure/room1.pem:/secure/room1.pem:ro
      - ./secure/room1.key:/secure/room1.key:ro
      - ./secure/room1.json5:/secure/room1.json5:ro

  room2:
    <<: *agent
    command: ["zone", "six_rooms", "--zone", "room2", "--config", "/secure/room2.json5", "--run-id", "compose"]
    volumes:
      - ./secure/ca.pem:/secure/ca.pem:ro
      - ./secure/room2.pem:/secure/room2.pem:ro
      - ./secure/room2.key:/secure/room2.key:ro
      - ./secure/room2.json5:/secure/room2.json5:ro

  room3:
    <<: *agent
    command: ["zone", "six_rooms", "--zone", "room3", "--config", "/secure/room3.json5", "--run-id", "compose"]
    volumes:
      - ./secure/ca.pem:/secure/ca.pem:ro
      - ./secure/room3.pem:/secure/room3.pem:ro
      - ./secure/room3.key:/secure/room3.key:ro
      - ./secure/room3.json5:/secure/room3.json5:ro

  room4:
    <<: *agent
    command: ["zone", "six_rooms", "--zone", "room4", "--config", "/secure/room4.json5", "--run-id", "compose"]
    volumes:
      - ./secure/ca.pem:/secure/ca.pem:ro
      - ./secure/room4.pem:/secure/room4.pem:ro
      - ./secure/room4.key:/secure/room4.key:ro
      - ./secure/room4.json5:/secure/room4.json5:ro

  room5:
    <<: *agent
    command: ["zone", "six_rooms", "--zone", "room5", "--config", "/secure/room5.json5", "--run-id", "compose"]
    volumes:
      - ./secure/ca.pem:/secure/ca.pem:ro
      - ./secure/room5.pem:/secure/room5.pem:ro
      - ./secure/room5.key:/secure/room5.key:ro
      - ./secure/room5.json5:/secure/room5.json5:ro

  room6:
    <<: *agent
    command: ["zone", "six_rooms", "--zone", "room6", "--config", "/secure/room6.json5", "--run-id", "compose"]
    volumes:
      - ./secure/ca.pem:/secure/ca.pem:ro
      - ./secure/room6.pem:/secure/room6.pem:ro
      - ./secure/room6.key:/secure/room6.key:ro
      - ./secure/room6.json5:/secure/room6.json5:ro
