# The dmpc image: one image for every process of a building (router, coordinator, plant, zones);
# the service's command picks the role, e.g. `zone six_rooms --zone room1 --mode client --connect tcp/router:7447`.
# The base image is a build argument: python:3.11-slim by default; any Debian-like image with
# python3 (3.11 or later) and its venv module will do, e.g. the Debian image .ci/containers.sh
# makes for podman where no registry is reachable (`--build-arg BASE=localhost/bookworm-py:local`).
# tests/test_containers.py (pytest -m container) runs docker-compose.yml with this image under podman.
ARG BASE=python:3.11-slim
FROM ${BASE}

# dmpc and its dependencies go to a virtualenv (Debian's python3 has no pip for the system).
ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MPLBACKEND=Agg \
    VIRTUAL_ENV=/opt/dmpc \
    PATH=/opt/dmpc/bin:$PATH
# Run directories go to /runs (mount a volume there); zenoh's session port. Set before the
# installation: every step after it copies a 1 GB layer on a storage driver without overlays.
WORKDIR /runs
EXPOSE 7447/tcp
ENTRYPOINT ["dmpc"]
CMD ["--help"]

# Every dependency (casadi with IPOPT, eclipse-zenoh, numpy, pandas, pvlib, matplotlib) ships
# manylinux wheels: no compiler needed. The dependencies first, from pyproject.toml alone: a change
# to the sources rebuilds only the last two steps. Then the package (.dockerignore: the sources only).
COPY pyproject.toml /src/
RUN python3 -m venv /opt/dmpc \
 && python3 -c "import tomllib; print('\n'.join(tomllib.load(open('/src/pyproject.toml', 'rb'))['project']['dependencies']))" > /tmp/requirements.txt \
 && pip install -r /tmp/requirements.txt \
 && rm /tmp/requirements.txt
COPY . /src/
RUN pip install --no-deps /src && dmpc check six_rooms
