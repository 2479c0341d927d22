# The six-room reference building as containers: a Zenoh router, the coordinator, the plant and one
# zone agent per room, all from the image the Dockerfile builds. Every agent is a client of the
# router, found by its service name (tcp/router:7447); they share one --run-id.
#
#   docker compose up --build --abort-on-container-exit --exit-code-from coordinator
#   # results in ./runs/six_rooms-compose (kpis.json, timeseries.csv, plots/, events.jsonl)
#   DMPC_DAYS=0.25 docker compose up ...     # a shorter run (simulated days; default 1)
#   DMPC_ROUTER_PORT=17447 docker compose up ...   # the router on another port of the host
#
# Run on podman (podman-compose 1.0.3; .ci/containers.sh installs it and builds the image) by
# tests/test_containers.py, with the same KPIs as the same steps run as processes:
#   podman-compose up --abort-on-container-exit; podman-compose down
# (podman-compose ignores --exit-code-from: read the coordinator's with `podman inspect`).
# tests/test_deployment.py checks every command against the dmpc CLI and runs the same commands as
# plain processes.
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
      - "${DMPC_ROUTER_PORT:-7447}:7447"
    # Alternative: the official zenohd image with the config in deploy/ (same endpoint):
    #   image: eclipse/zenoh:1.10.2
    #   command: ["-c", "/cfg/router.json5"]
    #   volumes:
    #     - ./deploy:/cfg:ro

  coordinator:
    <<: *agent
    command: ["coordinator", "six_rooms", "--mode", "client", "--connect", "tcp/router:7447", "--run-id", "compose",
              "--days", "${DMPC_DAYS:-1}", "--out", "/runs/six_rooms-compose"]
    volumes:
      - ./runs:/runs

  plant:
    <<: *agent
    command: ["plant", "six_rooms", "--mode", "client", "--connect", "tcp/router:7447", "--run-id", "compose", "--days", "${DMPC_DAYS:-1}"]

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
