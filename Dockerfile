# SAC-CLF dashboard for a demo: CPU-only torch, the package, a non-root user, port 8080.
#   docker build -t sacclf .
#   docker run --rm -p 8080:8080 sacclf        # then open http://127.0.0.1:8080
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    SACCLF_STATIC_DIR=/opt/sacclf/static \
    NUMBA_CACHE_DIR=/opt/sacclf/numba-cache

# torch first and from the CPU index: the default wheel pulls several GB of CUDA libraries.
RUN pip install --no-cache-dir torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

WORKDIR /opt/sacclf
COPY pyproject.toml README.md ./
COPY sacclf_core ./sacclf_core
COPY app ./app
COPY static ./static
# The numba kernels are compiled now (about 45 s) into NUMBA_CACHE_DIR, which the user owns: a
# container's first training run loads them in about a second instead of compiling them.
RUN pip install --no-cache-dir . \
    && useradd --create-home --uid 10001 --shell /usr/sbin/nologin sacclf \
    && python -m sacclf_core.precompile \
    && chown -R 10001 /opt/sacclf/numba-cache
USER 10001
WORKDIR /home/sacclf

EXPOSE 8080
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8080', timeout=4)"]
# Run directories (checkpoints, traces) go to /home/sacclf/runs; mount a volume there to keep them.
CMD ["sacclf-dashboard", "--host", "0.0.0.0", "--port", "8080"]
