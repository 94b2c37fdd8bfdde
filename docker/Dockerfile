# defectfix images, built from the repository root:
#
#   docker build -f docker/Dockerfile --target service -t defectfix-service .   # REST service (default)
#   docker build -f docker/Dockerfile --target worker  -t defectfix-worker .    # batch / Dask worker
#
# Stages: "builder" installs defectfix with the CPU build of torch 2.13.0 into a virtual
# environment; "runtime" copies only that environment onto a clean slim Python and adds a
# non-root user; "worker" and "service" differ in their command and health check.

ARG PYTHON_VERSION=3.11

# ---- builder ---------------------------------------------------------------------------------
FROM python:${PYTHON_VERSION}-slim-bookworm AS builder

ENV PIP_DISABLE_PIP_VERSION_CHECK=1 \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH

# The CPU wheel of torch first, from PyTorch's CPU index: the [fast] extra's torch==2.13.0 is then
# already met and pip does not pull the CUDA build (gigabytes) from PyPI.
RUN python -m venv /opt/venv \
    && pip install --no-cache-dir --index-url https://download.pytorch.org/whl/cpu torch==2.13.0

WORKDIR /src
COPY pyproject.toml README.md ./
COPY solvers ./solvers
COPY defectfix ./defectfix
RUN pip install --no-cache-dir "/src[fast,service,batch]" \
    && python -c "import torch, defectfix.batch, distributed; assert torch.__version__.startswith('2.13.0')"

# ---- runtime ---------------------------------------------------------------------------------
FROM python:${PYTHON_VERSION}-slim-bookworm AS runtime

ENV VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    MPLBACKEND=Agg \
    DEFECTFIX_CACHE_DIR=/cache \
    DEFECTFIX_DATA_DIR=/data \
    DEFECTFIX_ARTIFACTS_DIR=/artifacts

# Dask config: the nannies of `dask worker` leave MALLOC_TRIM_THRESHOLD_ unset; set, it fixes
# glibc's mmap threshold and the correction's large NumPy temporaries get much slower
# (see defectfix.executors.local_cluster).
RUN groupadd --system --gid 10001 defectfix \
    && useradd --system --uid 10001 --gid defectfix --create-home --home-dir /home/defectfix defectfix \
    && mkdir -p /cache /data /artifacts /etc/dask \
    && chown defectfix:defectfix /cache /data /artifacts \
    && printf 'distributed:\n  nanny:\n    pre-spawn-environ:\n      MALLOC_TRIM_THRESHOLD_: null\n' \
       > /etc/dask/defectfix.yaml

COPY --from=builder /opt/venv /opt/venv

USER 10001:10001
WORKDIR /home/defectfix
VOLUME ["/cache", "/data", "/artifacts"]

# ---- batch / Dask worker ---------------------------------------------------------------------
FROM runtime AS worker

# The worker's HTTP server answers /health on its dashboard port.
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8789/health', timeout=4)"]

CMD ["dask", "worker", "tcp://scheduler:8786", "--nworkers", "1", "--nthreads", "1", \
     "--dashboard-address", ":8789", "--local-directory", "/tmp/dask-worker"]

# ---- REST service (the default target: last stage) -------------------------------------------
FROM runtime AS service

EXPOSE 8000

HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/v1/health', timeout=4)"]

CMD ["defectfix", "serve", "--host", "0.0.0.0", "--port", "8000"]
