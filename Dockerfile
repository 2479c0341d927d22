# The dmpc image: one image for every process of a building (router, coordinator, plant, zones);
# the service's command picks the role, e.g. `zone six_rooms --zone room1 --mode client --connect tcp/router:7447`.
# Not yet built on a Docker engine (none on the build machines): tests/test_deployment.py checks
# the compose file's commands against the CLI and runs them as plain processes.
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MPLBACKEND=Agg

WORKDIR /src
# Every dependency (casadi with IPOPT, eclipse-zenoh, numpy, pandas, pvlib, matplotlib) ships
# manylinux wheels: no compiler needed.
COPY pyproject.toml README.md ./
COPY dmpc ./dmpc
COPY agents ./agents
COPY coordinator ./coordinator
COPY plant ./plant
COPY messages ./messages
COPY scenarios ./scenarios
COPY deploy ./deploy
RUN pip install . && dmpc check six_rooms

# Run directories go to /runs (mount a volume there); zenoh's session port.
WORKDIR /runs
EXPOSE 7447/tcp
ENTRYPOINT ["dmpc"]
CMD ["--help"]
