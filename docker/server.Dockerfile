# syntax=docker/dockerfile:1
# The steerlab server (API, web UI, recorder, training jobs):
#   docker build -f docker/server.Dockerfile -t steerlab/server .
# EXTRAS=server leaves out torch (no training in this container); on x86_64 PyPI's torch is
# the large CUDA build: pass PIP_EXTRA_ARGS="--extra-index-url <a CPU wheel index>" for a CPU one.
FROM python:3.11-slim
ARG EXTRAS=server,train
ARG PIP_EXTRA_ARGS=""
WORKDIR /app
COPY pyproject.toml README.md ./
COPY robot_agent ./robot_agent
COPY server ./server
COPY web ./web
RUN pip install --no-cache-dir ${PIP_EXTRA_ARGS} ".[${EXTRAS}]"
RUN useradd --create-home --uid 1000 steerlab && mkdir -p /data && chown steerlab /data
USER steerlab
ENV PYTHONUNBUFFERED=1 STEERLAB_DATA_DIR=/data
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=5s --start-period=30s --retries=3 \
    CMD python -c "import urllib.request,sys; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/api/health', timeout=4).status != 200)"
CMD ["steerlab", "serve", "--host", "0.0.0.0", "--port", "8000", "--data-dir", "/data"]
