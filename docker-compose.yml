# The six-room reference building as containers: a Zenoh router, the coordinator, the plant and one
# zone agent per room, all from the image the Dockerfile builds. Every agent is a client of the
# router, found by its service name (tcp/router:7447); they share one --run-id.
#
#   docker compose up --build -d
#   docker wait "$(docker compose ps -q coordinator)"   # until the run ends; prints its exit status
#   docker compose down                                 # the router runs until it is stopped
#   # results in ./runs/six_rooms-compose (kpis.json, timeseries.csv, plots/, events.jsonl)
#
#   DMPC_DAYS=0.25 docker compose up ...            # a shorter run (simulated days; default 1)
#   DMPC_ROUTER_PORT=17447 docker compose up ...    # the router on another port of the host
#
# The run's key: with DMPC_RUN_KEY set (64 hex digits), every agent signs and checks the coordinator's
# commands and the plant's messages with it, so nobody else on the bus is obeyed; without it every
# agent warns that it obeys any sender (docs/deployment.md, the threat model). Give agents on other
# machines the same key (their DMPC_RUN_KEY, or --key-file).
#   export DMPC_RUN_KEY=$(openssl rand -hex 32)     # or: dmpc key --out run.key; export DMPC_RUN_KEY=$(cat run.key)
#
# Not `up --abort-on-container-exit` (nor --exit-code-from, which implies it): the zones and the
# plant exit as soon as the coordinator ends the run, while it still writes its results, and
# compose then stops the coordinator too (done so by hand under podman: the coordinator was drawing
# its plots, "dmpc: interrupted", status 130).
#
# Run on podman 4.3 with podman-compose 1.0.3 (Debian's; `bash .ci/containers.sh` installs them
# with their settings and builds the image as localhost/dmpc:latest) by tests/test_containers.py,
# `pytest -m container`, with the KPIs and time series of the same steps run as processes:
#   . /tmp/dmpc-containers/env                      # the settings .ci/containers.sh wrote
#   podman-compose up -d                            # containers <project>_<service>_1, <project> = this folder's name
#   podman wait <project>_coordinator_1
#   podman-compose down; podman network rm <project>_default   # 1.0.3's down leaves the network
# tests/test_deployment.py checks every command against the dmpc CLI and runs the same commands as
# plain processes.
#
# Agents on other machines can join through the published port:
#   dmpc zone six_rooms --zone room3 --mode client --connect tcp/<docker host>:7447 --run-id compose

x-agent: &agent
  build: .            # one image for all (same context: built once, then cached)
  image: dmpc:latest
  environment:
    PYTHONUNBUFFERED: "1"
    DMPC_RUN_KEY: "${DMPC_RUN_KEY}"   # the run's key (hex), the same in every agent; unset: none, and they say so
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
