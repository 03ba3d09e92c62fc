# The Jetson image (compose profile jetson): an L4T base with NVIDIA's PyTorch for Jetson.
#
# NVIDIA's NGC PyTorch container for integrated GPUs (-igpu) is built on L4T for JetPack 6
# (Jetson Orin) and ships NVIDIA's own torch build (a version like 2.6.0a0+...), which the
# package's `torch>=2.3.0a0,<3` accepts, on Ubuntu 24.04 with Python 3.12 (BRIS needs
# >= 3.11). Pick the tag that matches the JetPack on the module (`cat /etc/nv_tegra_release`,
# deploy/README.md) and build on the Jetson itself (arm64):
#   docker compose --profile jetson build
ARG BASE=nvcr.io/nvidia/pytorch:25.01-py3-igpu
FROM ${BASE}
ENV PIP_NO_CACHE_DIR=1 PYTHONUNBUFFERED=1
WORKDIR /opt/bris
COPY pyproject.toml README.md ./
COPY schemas schemas
COPY shared shared
COPY services services
# Keep NVIDIA's torch: freeze what the base image has as constraints, so that pip resolves
# BRIS's dependencies around it instead of replacing it with a PyPI wheel.
RUN python3 -m pip freeze | grep -iE '^(torch|numpy)==' > /tmp/keep-nvidia.txt || true; \
    python3 -m pip install -c /tmp/keep-nvidia.txt '.[hardware,arm,control,joystick]' \
    && python3 -c "import torch, bris.shared; print('torch', torch.__version__, 'cuda', torch.cuda.is_available())"
# The healthcheck probe (compose.yaml); certificates are mounted at run time, never built in.
COPY deploy/tools/netcheck.py deploy/tools/netcheck.py
ENTRYPOINT ["bris"]
