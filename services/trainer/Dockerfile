# The trainer service image: torch (CPU) + Stable-Baselines3 + MuJoCo/Gymnasium; no transformers (vectors come
# from the encoder over HTTP).
# Build from the repository root (it needs shared/ and services/envs/):
#   docker build -f services/trainer/Dockerfile -t inclet-trainer .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# torch first and pinned, from the CPU wheel index (the default index would fetch a multi-GB CUDA build).
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0

WORKDIR /app
COPY shared /app/shared
COPY services/envs /app/services/envs
COPY services/trainer /app/services/trainer
RUN pip install /app/shared /app/services/envs /app/services/trainer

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
