# The GPU workstation image (compose profile workstation): perception on CUDA PyTorch, the
# console. x86-64 with an NVIDIA GPU and the NVIDIA Container Toolkit (deploy/README.md).
FROM python:3.11-slim
ENV PIP_NO_CACHE_DIR=1 PYTHONUNBUFFERED=1
WORKDIR /opt/bris
# PyTorch's CUDA 12.4 build (it brings its CUDA runtime as wheels; the host needs only the
# driver). TORCH_CUDA picks another build, e.g. cu126, matching the host's driver.
ARG TORCH_VERSION=2.5.1
ARG TORCH_CUDA=cu124
RUN pip install "torch==${TORCH_VERSION}" --index-url "https://download.pytorch.org/whl/${TORCH_CUDA}"
COPY pyproject.toml README.md ./
COPY schemas schemas
COPY shared shared
COPY services services
# Install around the CUDA torch above (constraints keep it). An extra the package does not
# define is only a warning, so this line holds while the perception and console extras land.
RUN pip freeze | grep -i '^torch==' > /tmp/keep-cuda.txt \
    && pip install -c /tmp/keep-cuda.txt '.[gpu,console]'
# The healthcheck probe (compose.yaml); certificates are mounted at run time, never built in.
COPY deploy/tools/netcheck.py deploy/tools/netcheck.py
ENTRYPOINT ["bris"]
