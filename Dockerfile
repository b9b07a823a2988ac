# SAC-CLF dashboard for a demo: Debian's Python, CPU-only torch, the package, a non-root user.
#   docker build -t sacclf .                      # torch from the pytorch CPU index (needs internet)
#   docker build --network host --build-arg TORCH_FIND_LINKS=http://127.0.0.1:8000/ -t sacclf .
#                                                 # torch from a wheel directory served over HTTP
#   docker run --rm -p 8080:8080 -v sacclf-runs:/home/sacclf/runs sacclf   # http://127.0.0.1:8080
#   docker run --rm -p 9000:9000 sacclf --port 9000                         # any dashboard option
# docs/docker.md is the presenter's guide; scripts/docker-smoke.sh builds the image and checks it.
ARG BASE=debian:bookworm-slim

# Debian's Python, shared by the two stages below (the runtime has no pip, venv module or compiler).
FROM ${BASE} AS python
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 \
    && rm -rf /var/lib/apt/lists/*

# Build stage: a venv with the pinned set, the package, then what the runtime never uses removed.
FROM python AS build
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3-venv \
    && rm -rf /var/lib/apt/lists/* \
    && python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
COPY docker/requirements.lock /tmp/requirements.lock
# torch first, alone and pinned (torch==2.13.0+cpu in the lock): PyPI's Linux wheel is a CUDA build
# of several GB. TORCH_FIND_LINKS (a directory listing over HTTP, or a path) replaces the index on a
# machine that cannot reach it.
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG TORCH_FIND_LINKS=
# A machine whose HTTPS goes through an inspecting proxy passes its CA bundle as the build secret
# pip-cert (`docker build --secret id=pip-cert,src=/etc/ssl/certs/ca-certificates.crt`): used by
# pip here, never stored in a layer.
# hadolint ignore=DL3013
RUN --mount=type=secret,id=pip-cert \
    if [ -s /run/secrets/pip-cert ]; then export PIP_CERT=/run/secrets/pip-cert; fi \
    && if [ -n "$TORCH_FIND_LINKS" ]; then set -- --no-index --find-links "$TORCH_FIND_LINKS"; \
    else set -- --index-url "$TORCH_INDEX_URL"; fi \
    && pip install --no-deps "$@" -c /tmp/requirements.lock torch
RUN --mount=type=secret,id=pip-cert \
    if [ -s /run/secrets/pip-cert ]; then export PIP_CERT=/run/secrets/pip-cert; fi \
    && pip install -r /tmp/requirements.lock
COPY pyproject.toml README.md /src/
COPY sacclf_core /src/sacclf_core
COPY app /src/app
# The package without its source tree in the image; pip check fails if the lock misses a dependency.
# Then, measured (docs/docker.md): pip and setuptools, torch's C++ test programs, headers and
# test libraries, and the packages' own test suites go (about 250 MB). torch_shm_manager stays.
RUN pip install --no-deps --no-build-isolation /src \
    && pip check \
    && python -m pip uninstall -y -q setuptools pip \
    && site=/opt/venv/lib/python3.11/site-packages \
    && find "$site/torch/bin" -type f ! -name torch_shm_manager -delete \
    && rm -rf "$site/torch/test" "$site/torch/include" "$site/torch/share" "$site"/torch/lib/lib*test*.so \
    && find "$site" -depth -type d -name tests -prune -exec rm -rf {} + \
    && rm -rf /src

# Runtime stage: Python, the venv, the dashboard's assets, and the numba kernels compiled.
FROM python
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    SACCLF_STATIC_DIR=/opt/sacclf/static \
    SACCLF_PORT_FILE=/tmp/sacclf-dashboard.port \
    NUMBA_CACHE_DIR=/opt/sacclf/numba-cache \
    NUMBA_CPU_NAME=generic
RUN groupadd --gid 10001 sacclf \
    && useradd --create-home --uid 10001 --gid 10001 --shell /usr/sbin/nologin sacclf \
    && install -d -o 10001 -g 10001 /opt/sacclf/numba-cache /home/sacclf/runs
COPY --from=build /opt/venv /opt/venv
COPY static /opt/sacclf/static
# The kernels are compiled now (about 45 s), as the user and into the cache the user owns, by the
# installed package: numba keys its cache by the source file's path and stamp, so the precompile
# runs here, in the final stage, from / (-P: nothing from the working directory on sys.path).
# NUMBA_CPU_NAME=generic keys and compiles them for any x86-64 CPU rather than the build machine's,
# so a container on another CPU loads them too (its cost in filter speed: docs/docker.md).
USER 10001
WORKDIR /
RUN python -P -m sacclf_core.precompile
WORKDIR /home/sacclf
# Run directories (checkpoints, traces) go to /home/sacclf/runs: mount a volume there to keep them.
VOLUME /home/sacclf/runs
EXPOSE 8080
# The port really served, from the file the dashboard writes once it listens (viser takes the next
# free port when the one asked for is busy; `--port 9000` moves it too).
HEALTHCHECK --interval=10s --timeout=6s --start-period=60s --retries=3 \
    CMD ["python", "-P", "-m", "app.healthcheck"]
# Exec form, so that SIGTERM (docker stop) reaches the dashboard, which checkpoints the run.
# Options after the image name replace CMD and reach the dashboard: `docker run IMAGE --port 9000`.
ENTRYPOINT ["sacclf-dashboard", "--host", "0.0.0.0"]
CMD ["--port", "8080"]
