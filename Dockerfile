# dmil-server: the DMIL policy server with the shipped bundles baked in.
#
#   docker build -t dmil-server .
#   docker run -p 8000:8000 -p 7447:7447 -e DMIL_TOKEN=change-me -v dmil-state:/var/lib/dmil dmil-server
#
# torch: a CPU wheel in wheels/ (e.g. `pip download torch==2.13.0 --no-deps -d wheels/`) is installed when
# present; otherwise torch comes from PyTorch's CPU wheel index (TORCH_INDEX_URL). PyPI's Linux torch is the
# multi-GB CUDA build, which this image does not want.
FROM python:3.11-slim

ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# A venv, so the same file builds on a base image that has python3 but no pip.
RUN python3 -m venv /opt/dmil
ENV PATH=/opt/dmil/bin:$PATH

# The largest layer first (it changes least): torch for the CPU. wheels/ is bind-mounted, not copied, so the
# wheel itself is in no layer. torch's own tests and C++ headers (145 MB; only C++ extensions need the headers)
# are not needed to serve.
RUN --mount=type=bind,source=wheels,target=/tmp/wheels \
    set -eu; \
    if ls /tmp/wheels/torch-"${TORCH_VERSION}"*.whl >/dev/null 2>&1; then \
        pip install /tmp/wheels/torch-"${TORCH_VERSION}"*.whl; \
    else \
        pip install --index-url "${TORCH_INDEX_URL}" --extra-index-url https://pypi.org/simple "torch==${TORCH_VERSION}"; \
    fi; \
    site="$(python3 -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"; \
    rm -rf "${site}/torch/test" "${site}/torch/include"

# The package with the server's dependencies only (no simulators, no test tools).
WORKDIR /opt/dmil/src
COPY pyproject.toml README.md ./
COPY dmil_deploy/ dmil_deploy/
COPY server/ server/
COPY sim_clients/ sim_clients/
# Every dependency is pinned in pyproject.toml (DL3013 cannot see that).
# hadolint ignore=DL3013
RUN pip install ".[server]" && rm -rf build ./*.egg-info

COPY bundles/ /opt/dmil/bundles/

RUN useradd --system --uid 10001 --home-dir /var/lib/dmil --shell /usr/sbin/nologin dmil \
    && mkdir -p /var/lib/dmil \
    && chown dmil:dmil /var/lib/dmil
USER 10001:10001
WORKDIR /var/lib/dmil

ENV DMIL_BUNDLES=/opt/dmil/bundles/metaworld-ml45,/opt/dmil/bundles/panda \
    DMIL_HOST=0.0.0.0 \
    DMIL_PORT=8000 \
    DMIL_ZENOH_LISTEN=tcp/0.0.0.0:7447 \
    DMIL_STATE_DIR=/var/lib/dmil \
    DMIL_READS=robots \
    OMP_NUM_THREADS=1

VOLUME ["/var/lib/dmil"]
EXPOSE 8000 7447

HEALTHCHECK --interval=10s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python3", "-c", "import os, urllib.request as u; u.urlopen(f\"http://127.0.0.1:{os.environ.get('DMIL_PORT', '8000')}/v2/health/ready\", timeout=4)"]

ENTRYPOINT ["dmil-server"]
