# dmil-server: the DMIL policy server with the shipped bundles baked in.
#
#   docker build -t dmil-server .
#   docker run -p 8000:8000 -p 7447:7447 -e DMIL_TOKEN=change-me -v dmil-state:/var/lib/dmil dmil-server
#
# torch: a CPU wheel in wheels/ (e.g. `pip download torch==2.13.0 --no-deps -d wheels/`) is installed when
# present; otherwise torch comes from PyTorch's CPU wheel index (TORCH_INDEX_URL). PyPI's Linux torch is the
# multi-GB CUDA build, which this image does not want.
# Two stages: the build stage installs into a venv and trims it; the image takes only that venv (no pip, no build
# layers). BASE_IMAGE: another image with python3 and venv (one made locally: scripts/container-smoke.sh).
ARG BASE_IMAGE=python:3.11-slim

# ------------------------------------------------------------------------------------------------ build stage
FROM ${BASE_IMAGE} AS build

ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu

ENV PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# A venv, so the same file builds on a base image that has python3 but no pip.
RUN python3 -m venv /opt/dmil
ENV PATH=/opt/dmil/bin:$PATH

# The largest step first (it changes least): torch for the CPU. wheels/ is bind-mounted, not copied, so the wheel
# itself is in no layer.
RUN --mount=type=bind,source=wheels,target=/tmp/wheels \
    set -eu; \
    if ls /tmp/wheels/torch-"${TORCH_VERSION}"*.whl >/dev/null 2>&1; then \
        pip install /tmp/wheels/torch-"${TORCH_VERSION}"*.whl; \
    else \
        pip install --index-url "${TORCH_INDEX_URL}" --extra-index-url https://pypi.org/simple "torch==${TORCH_VERSION}"; \
    fi

# The package with the server extra only: what dmil-server imports (no simulators, no test tools, no `dev`).
WORKDIR /opt/dmil/src
COPY pyproject.toml README.md ./
COPY dmil_deploy/ dmil_deploy/
COPY server/ server/
COPY sim_clients/ sim_clients/
# Every dependency is pinned in pyproject.toml (DL3013 cannot see that).
# hadolint ignore=DL3013
RUN pip install ".[server]" && rm -rf build ./*.egg-info

# What serving never loads (about 200 MB): the packages' own test suites; torch's C++ headers and test binaries
# (torch/bin but torch_shm_manager); pyarrow's C++ headers, Cython sources, Arrow Flight (an RPC framework; the
# server reads .parquet files only) and the copies of libraries that nothing links under those names; pip.
# The import check fails the build if a removal broke what the server imports.
RUN set -eu; \
    site="$(python3 -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"; \
    find "${site}" -depth -type d -name tests -exec rm -rf {} +; \
    rm -rf "${site}/torch/test" "${site}/torch/include" "${site}/onnx/backend/test/data"; \
    find "${site}/torch/bin" -mindepth 1 -not -name torch_shm_manager -exec rm -rf {} +; \
    pa="${site}/pyarrow"; \
    rm -rf "${pa}/include" "${pa}/src" "${pa}"/*.pyx "${pa}"/*.pxd "${pa}"/*.pxi "${pa}"/_pyarrow_cpp_tests.* \
        "${pa}/flight.py" "${pa}"/_flight.* "${pa}"/libarrow_flight.so* "${pa}"/libarrow_python_flight.so* \
        "${pa}/libarrow_python.so" "${pa}"/libarrow_python.so.*.*.* \
        "${pa}/libarrow_python_parquet_encryption.so" "${pa}"/libarrow_python_parquet_encryption.so.*.*.*; \
    python3 -m pip uninstall --yes pip; \
    python3 -I -c "import io, server.app, server.cli, torch, torch.func, onnx, onnxruntime, h5py; \
import pyarrow as pa, pyarrow.compute as pc, pyarrow.parquet as pq; f = io.BytesIO(); \
pq.write_table(pa.table({'x': [1.0, 2.0]}), f); t = pq.read_table(io.BytesIO(f.getvalue())); \
assert pc.sum(t['x']).as_py() == 3.0; print('the server imports; a .parquet round trip')"; \
    rm -rf /opt/dmil/src

# ------------------------------------------------------------------------------------------------ the image
FROM ${BASE_IMAGE}

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1
COPY --from=build /opt/dmil /opt/dmil
ENV PATH=/opt/dmil/bin:$PATH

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
