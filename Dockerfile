# SAC-CLF dashboard for a demo: CPU-only torch, the package, a non-root user, port 8080.
#   docker build -t sacclf .
#   docker run --rm -p 8080:8080 sacclf        # then open http://127.0.0.1:8080
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    SACCLF_STATIC_DIR=/opt/sacclf/static

# torch first and from the CPU index: the default wheel pulls several GB of CUDA libraries.
RUN pip install --no-cache-dir torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

WORKDIR /opt/sacclf
COPY pyproject.toml README.md ./
COPY sacclf_core ./sacclf_core
COPY app ./app
COPY static ./static
RUN pip install --no-cache-dir . \
    && useradd --create-home --uid 10001 --shell /usr/sbin/nologin sacclf
USER 10001
WORKDIR /home/sacclf

EXPOSE 8080
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8080', timeout=4)"]
# Run directories (checkpoints, traces) go to /home/sacclf/runs; mount a volume there to keep them.
CMD ["sacclf-dashboard", "--host", "0.0.0.0", "--port", "8080"]
