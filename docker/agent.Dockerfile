# syntax=docker/dockerfile:1
# The steerlab robot agent, multi-arch (linux/amd64 and linux/arm64, e.g. a Jetson):
#   docker buildx build --platform linux/amd64,linux/arm64 -f docker/agent.Dockerfile -t steerlab/agent .
# Debian bookworm (glibc 2.36) userland, so the eclipse-zenoh wheels (glibc >= 2.28) install
# even where the host OS is older (JetPack 4.x / Ubuntu 18.04, glibc 2.27). See docs/real_robot.md.
ARG PYTHON_VERSION=3.11
# Set by buildx per platform (amd64, arm64); picks the pyrealsense2 stage below.
ARG TARGETARCH

FROM python:${PYTHON_VERSION}-slim AS base
RUN apt-get update && apt-get install -y --no-install-recommends \
        libusb-1.0-0 libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0 \
    && rm -rf /var/lib/apt/lists/*

# --- pyrealsense2: a PyPI wheel on amd64; built from source on arm64 (PyPI has no aarch64 wheel).
FROM base AS realsense-amd64
RUN pip install --no-cache-dir "pyrealsense2>=2.54"

FROM base AS librealsense-build
ARG LIBREALSENSE_TAG=v2.56.3
RUN apt-get update && apt-get install -y --no-install-recommends \
        git ca-certificates cmake build-essential pkg-config libusb-1.0-0-dev libssl-dev \
    && rm -rf /var/lib/apt/lists/*
# RSUSB backend: user-space USB, no kernel patches on the host.
RUN git clone --depth 1 --branch "${LIBREALSENSE_TAG}" https://github.com/IntelRealSense/librealsense.git /src \
    && cmake -S /src -B /build -DCMAKE_BUILD_TYPE=Release -DFORCE_RSUSB_BACKEND=ON \
        -DBUILD_PYTHON_BINDINGS=ON -DPYTHON_EXECUTABLE=/usr/local/bin/python \
        -DBUILD_EXAMPLES=OFF -DBUILD_GRAPHICAL_EXAMPLES=OFF -DBUILD_TOOLS=OFF -DBUILD_UNIT_TESTS=OFF \
        -DCHECK_FOR_UPDATES=OFF \
    && cmake --build /build -j"$(nproc)" \
    && mkdir -p /opt/rs/lib /opt/rs/python \
    && find /build -name 'librealsense2.so*' -exec cp -P {} /opt/rs/lib/ \; \
    && find /build -name 'pyrealsense2*.so' -exec cp {} /opt/rs/python/ \;

FROM base AS realsense-arm64
COPY --from=librealsense-build /opt/rs/lib/ /usr/local/lib/
COPY --from=librealsense-build /opt/rs/python/ /usr/local/lib/python3.11/site-packages/
RUN ldconfig && python -c "import pyrealsense2"

# --- the agent
FROM realsense-${TARGETARCH} AS agent
WORKDIR /app
COPY pyproject.toml README.md ./
COPY robot_agent ./robot_agent
COPY server ./server
COPY web ./web
COPY docker/healthcheck_agent.py ./docker/healthcheck_agent.py
# sim: MuJoCo for agent-sim; serial: pyserial for the Arduino; autopilot: onnxruntime.
RUN pip install --no-cache-dir ".[sim,serial,autopilot,openvino]"
ENV MUJOCO_GL=egl PYTHONUNBUFFERED=1
# The robot profile runs as root for USB/serial device access; the sim needs none.
RUN useradd --create-home --uid 1000 steerlab
USER steerlab
ENTRYPOINT []
CMD ["steerlab", "agent", "--help"]
