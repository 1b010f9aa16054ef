# The scanning-station service: `scanfuse serve` (FastAPI + uvicorn) on port 8000.
#
#   docker build -f docker/Dockerfile -t scanfuse .        # from the repository root: the root is the context
#   docker run --rm -p 8000:8000 -e SCANFUSE_TOKENS='station1=a-long-secret' -v scanfuse-data:/data scanfuse
#
# The server binds 0.0.0.0 here and refuses to do so without station tokens (SCANFUSE_TOKENS): the container
# exits with status 2 until they are given. USB passthrough for an OAK, the data volume and the health check
# are described in docker/README.md. Not built on the project's CI (no container engine there): hadolint and
# scripts/lint-docker.sh check this file instead.

ARG PYTHON_IMAGE=python:3.11-slim-bookworm

# --- build: scanfuse and its dependencies (all of them wheels: no compiler needed) into /opt/venv
FROM ${PYTHON_IMAGE} AS build
ENV PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/venv
WORKDIR /src
# Only what `pip install .` reads: the package metadata, the README it names, the three packages
# (ingest/ carries the shipped samples that the default session replays).
COPY pyproject.toml README.md ./
COPY fusion/ fusion/
COPY ingest/ ingest/
COPY service/ service/
# The live page's JavaScript (three.js, pinned and integrity-checked) from the npm registry: the page then
# needs no internet. Standard library only, so it runs before the install that packages it.
RUN python -m service.web.vendor \
    && /opt/venv/bin/pip install --no-cache-dir .

# --- runtime: the base image, the system libraries the wheels link against, the virtual environment
FROM ${PYTHON_IMAGE}

# What the wheels need from the system (checked with readelf on their shared objects):
#   libusb-1.0-0, libudev1    libOpen3D.so links both (DepthAI bundles its own libusb and needs neither)
#   libgl1, libegl1, libx11-6 libOpen3D.so links them even when only its registration (ICP) is used
#   libgomp1                  numba's OpenMP threading layer; without it numba falls back to "workqueue",
#                             which aborts when two sessions run parallel kernels at the same time
# Versions are not pinned (DL3008): Debian replaces a stable package's version at each point release and drops
# the old one from the archive, so a pin breaks the build; the base image tag is the pin.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends libusb-1.0-0 libudev1 libgl1 libegl1 libx11-6 libgomp1 \
    && rm -rf /var/lib/apt/lists/*

# A fixed, numeric, unprivileged user, so that volumes and Kubernetes' runAsNonRoot can rely on it.
# /data is created owned by it: a fresh named volume mounted there inherits that ownership.
RUN groupadd --system --gid 10001 scanfuse \
    && useradd --system --uid 10001 --gid scanfuse --create-home --home-dir /home/scanfuse \
       --shell /usr/sbin/nologin scanfuse \
    && install -d -o scanfuse -g scanfuse /data

COPY --from=build /opt/venv /opt/venv

ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    SCANFUSE_SERVER__HOST=0.0.0.0 \
    SCANFUSE_SERVER__PORT=8000 \
    SCANFUSE_DATA_DIR=/data \
    SCANFUSE_OUT_DIR=/data/out \
    NUMBA_CACHE_DIR=/home/scanfuse/.cache/numba \
    DEPTHAI_TELEMETRY=0 \
    DEPTHAI_DISABLE_FEEDBACK=1 \
    DEPTHAI_DISABLE_STARTUP_NOTIFICATIONS=1

# Fail the build, not the first ICP, when a system library is missing: these imports load every wheel's
# shared objects (open3d imports lazily in scanfuse, so nothing else would notice).
RUN python -c "import depthai, open3d, numba.np.ufunc.omppool, service.api" \
    && scanfuse --help > /dev/null

USER 10001:10001
# Compile the numba kernels once, into the user's NUMBA_CACHE_DIR: a first session would wait ~1 min for them.
RUN python -m service.warmup
# DepthAI writes its .cache/ under the working directory: keep it (and relative paths) on the data volume.
WORKDIR /data
EXPOSE 8000

# Liveness: GET /health answers without a token. No curl in the slim image, so Python's urllib; it follows
# SCANFUSE_SERVER__PORT (a port given with `scanfuse serve --port` is not seen here).
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import os, sys, urllib.request; port = os.environ.get('SCANFUSE_SERVER__PORT') or '8000'; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:' + port + '/health', timeout=4).status == 200 else 1)"]

CMD ["scanfuse", "serve"]
