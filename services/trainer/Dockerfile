# The trainer service image: torch (CPU) + Stable-Baselines3 + MuJoCo/Gymnasium and the pages (/ui/); no
# transformers (vectors come from the encoder over HTTP).
# Build from the repository root (it needs clients/python/, shared/ and services/envs/):
#   docker build -f services/trainer/Dockerfile -t inclet-trainer .
# With no container registry: docker/build-local-bases.sh, then --build-arg PYTHON_IMAGE=inclet-local/python:3.11-slim
# --build-arg TORCH_INDEX_URL= (docker compose --env-file docker/local.env does both).
ARG PYTHON_IMAGE=python:3.11-slim

# Everything is installed into a venv in a build stage; the final image copies the venv alone.
FROM ${PYTHON_IMAGE} AS build
# Empty: torch comes from docker/wheels/ or PyPI instead of the CPU wheel index.
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PATH=/opt/inclet/bin:$PATH
RUN python -m venv /opt/inclet
# torch first and pinned, from a wheel of docker/wheels/ or the CPU index (PyPI's default is a multi-GB CUDA build).
COPY docker/wheels /wheels
RUN pip install --find-links /wheels ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"} torch==2.13.0
# Third-party dependencies from the pyproject files alone: a code change reuses this layer.
COPY docker/requirements.py /app/docker/requirements.py
COPY clients/python/pyproject.toml /app/clients/python/pyproject.toml
COPY shared/pyproject.toml /app/shared/pyproject.toml
COPY services/envs/pyproject.toml /app/services/envs/pyproject.toml
COPY services/trainer/pyproject.toml /app/services/trainer/pyproject.toml
RUN python /app/docker/requirements.py /app/clients/python /app/shared /app/services/envs /app/services/trainer > /tmp/requirements.txt \
    && pip install -r /tmp/requirements.txt
COPY clients/python /app/clients/python
COPY shared /app/shared
COPY services/envs /app/services/envs
COPY services/trainer /app/services/trainer
# The pages' htmx and uPlot: already in the build context after `make install` (nothing is fetched then), else
# from the npm registry, pinned and checked; the package then carries them.
RUN python /app/services/trainer/src/inclet/trainer/web/vendor.py \
    && pip install --no-deps /app/clients/python /app/shared /app/services/envs /app/services/trainer

FROM ${PYTHON_IMAGE}
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PATH=/opt/inclet/bin:$PATH
# Mesa, for the watch page's offscreen MuJoCo rendering on the CPU (EGL, software rasteriser);
# before the venv, so a code change reuses this layer.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri \
    && rm -rf /var/lib/apt/lists/*
COPY --from=build /opt/inclet /opt/inclet
ENV MUJOCO_GL=egl \
    PYOPENGL_PLATFORM=egl
RUN useradd --create-home --uid 10001 --shell /usr/sbin/nologin inclet \
    && mkdir -p /data/runs \
    && chown -R inclet:inclet /data /home/inclet
USER inclet
WORKDIR /home/inclet

ENV HOME=/home/inclet \
    INCLET_TRAINER_RUNS_DIR=/data/runs \
    INCLET_TRAINER_HOST=0.0.0.0 \
    INCLET_TRAINER_PORT=8100
EXPOSE 8100
VOLUME ["/data/runs"]

HEALTHCHECK --interval=10s --timeout=5s --start-period=60s --retries=6 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('INCLET_TRAINER_PORT', '8100'), timeout=4)"]

ENTRYPOINT ["inclet-trainer", "serve"]
