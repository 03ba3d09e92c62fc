# CPU-only image of BRIS: every service, the simulator, the tools (compose profiles sim and
# synthetic; any x86-64 or arm64 host).
FROM python:3.11-slim
ENV PIP_NO_CACHE_DIR=1 PYTHONUNBUFFERED=1
# EGL with Mesa's software rasteriser for MuJoCo's offscreen renderer without a GPU
# (MUJOCO_GL=egl, the simulator's default); the same packages this project is built on.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/bris
# The pinned CPU wheel first: an unpinned torch would pull a multi-GB CUDA build.
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
COPY pyproject.toml README.md ./
COPY schemas schemas
COPY shared shared
COPY services services
# An extra the package does not define is only a warning (console: its web server).
RUN pip install '.[hardware,arm,control,sim,joystick,console]'
# The healthcheck probe (compose.yaml); certificates are mounted at run time, never built in.
COPY deploy/tools/netcheck.py deploy/tools/netcheck.py
ENV MUJOCO_GL=egl
ENTRYPOINT ["bris"]
