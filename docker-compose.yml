# The six-room reference building as containers: a Zenoh router, the coordinator, the plant and one
# zone agent per room, all from the image the Dockerfile builds. Every agent is a client of the
# router, found by its service name (tcp/router:7447); they share one --run-id.
#
# NOTE: not yet run on a Docker engine (none on the build machines). tests/test_deployment.py
# parses this file, checks every command against the dmpc CLI and runs the same commands as plain
# processes (router -> 127.0.0.1 and a free port, a few steps).
#
#   docker compose up --build --abort-on-container-exit --exit-code-from coordinator
#   # results in ./runs/six_rooms-compose (kpis.json, timeseries.csv, plots/, events.jsonl)
#
# Zones and plant exit when the coordinator ends the run; the router runs until it is stopped
# (--abort-on-container-exit stops it). Agents on other machines can join through the published
# port: dmpc zone six_rooms --zone room3 --mode client --connect tcp/<docker host>:7447 --run-id compose

x-agent: &agent
  build: .            # one image for all (same context: built once, then cached)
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
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    environment:
      PYTHONUNBUFFERED: "1"
    ports:
      - "7447:7447"
    # Alternative: the official zenohd image with the config in deploy/ (same endpoint):
    #   image: eclipse/zenoh:1.10.2
    #   command: ["-c", "/cfg/router.json5"]
    #   volumes:
    #     - ./deploy:/cfg:ro

  coordinator:
    <<: *agent
    command: ["coordinator", "six_rooms", "--mode", "client", "--connect", "tcp/router:7447", "--run-id", "compose",
              "--days", "1", "--out", "/runs/six_rooms-compose"]
    volumes:
      - ./runs:/runs

  plant:
    <<: *agent
    command: ["plant", "six_rooms", "--mode", "client", "--connect", "tcp/router:7447", "--run-id", "compose", "--days", "1"]

  room1:
    <<: *agent
    command: ["zone", "six_rooms", "--zone", "room1", "--mode", "client", "--connect", "tcp/router:7447", "--run-id", "compose"]

  room2:
    <<: *agent
    command: ["zone", "six_rooms", "--zone", "room2", "--mode", "client", "--connect", "tcp/router:7447", "--run-id", "compose"]

  room3:
    <<: *agent
    command: ["zone", "six_rooms", "--zone", "room3", "--mode", "client", "--connect", "tcp/router:7447", "--run-id", "compose"]

  room4:
    <<: *agent
    command: ["zone", "six_rooms", "--zone", "room4", "--mode", "client", "--connect", "tcp/router:7447", "--run-id", "compose"]

  room5:
    <<: *agent
    command: ["zone", "six_rooms", "--zone", "room5", "--mode", "client", "--connect", "tcp/router:7447", "--run-id", "compose"]

  room6:
    <<: *agent
    command: ["zone", "six_rooms", "--zone", "room6", "--mode", "client", "--connect", "tcp/router:7447", "--run-id", "compose"]
