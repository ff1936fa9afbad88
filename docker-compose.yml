# The local stack: Redis (the encoder's shared cache), the encoder service and the trainer service.
#   docker compose up --build                        # redis + encoder + trainer; pages on http://127.0.0.1:8100/ui/
#   docker compose --profile tensorboard up --build  # ... and TensorBoard on the runs volume
# Every setting comes from the environment (or a `.env` file beside this one). A variable listed here without a
# value is passed through when it is set and left out otherwise, so the service's own default applies (see the
# configuration table in README.md). No secrets live in this file: the optional shared API token is INCLET_API_TOKEN.
# With no container registry, build on base images made from Debian's packages (README, "Building offline"):
#   docker/build-local-bases.sh && docker compose --env-file docker/local.env up --build

# The base images and the torch index every image build uses (the defaults are the public ones).
x-build-args: &build-args
  PYTHON_IMAGE: ${INCLET_PYTHON_IMAGE:-python:3.11-slim}
  TORCH_INDEX_URL: ${INCLET_TORCH_INDEX_URL-https://download.pytorch.org/whl/cpu}

x-logging: &logging
  driver: json-file
  options:
    max-size: "10m"
    max-file: "3"

services:
  redis:
    image: ${INCLET_REDIS_IMAGE:-redis:7-alpine}
    command: ["redis-server", "--appendonly", "yes"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped
    logging: *logging

  encoder:
    build:
      context: .
      dockerfile: services/encoder/Dockerfile
      args: *build-args
    image: inclet-encoder:latest
    depends_on:
      redis:
        condition: service_healthy
    environment:
      # The LLM: smollm2 (default), gemma3-270m, a .gguf path, a model directory or a Hugging Face id.
      INCLET_ENCODER_MODEL: ${INCLET_ENCODER_MODEL:-smollm2}
      INCLET_ENCODER_REDIS_URL: ${INCLET_ENCODER_REDIS_URL:-redis://redis:6379/0}
      INCLET_ENCODER_HOST: 0.0.0.0
      INCLET_ENCODER_PORT: 8000
      # Empty means "no token": the encoder then requires none.
      INCLET_ENCODER_API_TOKEN: ${INCLET_API_TOKEN:-}
      # Demonstrations from an OpenAI-compatible server instead (README, "Imagining on a server").
      INCLET_ENCODER_GENERATOR_BACKEND:
      INCLET_ENCODER_GENERATOR_MODEL:
      INCLET_ENCODER_GENERATOR_URL:
      INCLET_ENCODER_GENERATOR_API_KEY:
      INCLET_ENCODER_GENERATOR_TIMEOUT_S:
      INCLET_ENCODER_GENERATOR_RETRIES:
      INCLET_ENCODER_GENERATOR_CONCURRENCY:
      INCLET_ENCODER_GENERATOR_EXTRA_BODY:
      INCLET_ENCODER_CONVERTED_MODEL_DIR:
      INCLET_ENCODER_BACKEND:
      INCLET_ENCODER_DEVICE:
      INCLET_ENCODER_DTYPE:
      INCLET_ENCODER_GENERATION_DTYPE:
      INCLET_ENCODER_DECODER:
      INCLET_ENCODER_TORCH_THREADS:
      INCLET_ENCODER_ADAPTIVE_THREADS:
      INCLET_ENCODER_CACHE_TTL_S:
      INCLET_ENCODER_MEMORY_CACHE_ITEMS:
      INCLET_ENCODER_REDIS_CONNECT_TIMEOUT_S:
      INCLET_ENCODER_REDIS_TIMEOUT_S:
      INCLET_ENCODER_REDIS_PROBE_S:
      INCLET_ENCODER_CLAIM_TTL_S:
      INCLET_ENCODER_MAX_QUEUED_SAMPLES:
      INCLET_ENCODER_REQUEST_DEADLINE_S:
      INCLET_ENCODER_MAX_NEW_TOKENS:
      INCLET_ENCODER_MAX_STATE_TOKENS:
      INCLET_ENCODER_TEMPERATURE:
      INCLET_ENCODER_TOP_K:
      INCLET_ENCODER_TOP_P:
      INCLET_ENCODER_MIN_P:
      INCLET_ENCODER_REPETITION_PENALTY:
      INCLET_ENCODER_SAMPLES_PER_DEMO:
      INCLET_ENCODER_OVERSAMPLE:
      INCLET_ENCODER_SHARE_BATCHES:
      INCLET_ENCODER_BATCH_ROWS:
      INCLET_ENCODER_MAX_BODY_BYTES:
      INCLET_ENCODER_CORS_ORIGINS:
      INCLET_ENCODER_LOG_LEVEL:
      INCLET_ENCODER_PUBLIC_DOCS:
      # Hugging Face ids: set HF_TOKEN for gated models (e.g. Llama-3.1-8B-Instruct); HF_HUB_OFFLINE=1 to forbid downloads.
      HF_TOKEN:
      HF_HUB_OFFLINE:
    volumes:
      # Downloaded Hugging Face models, the assembled Gemma GGUF and dequantised GGUF models (all under ~/.cache).
      - model-cache:/home/inclet/.cache
    ports:
      - "${INCLET_ENCODER_PUBLISH:-127.0.0.1:8000}:8000"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]
      interval: 10s
      timeout: 5s
      retries: 6
      # Loading the LLM comes first (SmolLM2 ~20 s on a small CPU; an 8B model from the hub takes much longer).
      start_period: 600s
    restart: unless-stopped
    logging: *logging

  trainer:
    build:
      context: .
      dockerfile: services/trainer/Dockerfile
      args: *build-args
    image: inclet-trainer:latest
    depends_on:
      encoder:
        condition: service_healthy
    environment:
      INCLET_TRAINER_RUNS_DIR: /data/runs
      # Where the pages (http://127.0.0.1:8100/ui/) look for experiment folders; unset: the runs volume.
      INCLET_TRAINER_EXPERIMENTS_DIR:
      INCLET_TRAINER_ENCODER_URL: ${INCLET_TRAINER_ENCODER_URL:-http://encoder:8000}
      INCLET_TRAINER_ENCODER_TOKEN: ${INCLET_API_TOKEN:-}
      INCLET_TRAINER_API_TOKEN: ${INCLET_API_TOKEN:-}
      INCLET_TRAINER_HOST: 0.0.0.0
      INCLET_TRAINER_PORT: 8100
      INCLET_TRAINER_ENCODER_DEADLINE_S:
      INCLET_TRAINER_ENCODER_TIMEOUT_S:
      # Unset: runs train on a local Ray inside this container. The `ray` profile's cluster: ray-head:6379.
      INCLET_TRAINER_RAY_ADDRESS:
      INCLET_TRAINER_RAY_CPUS:
      INCLET_TRAINER_RUN_CPUS:
      INCLET_TRAINER_RAY_NAMESPACE:
      RAY_AUTH_MODE: ${INCLET_RAY_AUTH_MODE:-disabled}
      RAY_AUTH_TOKEN: ${INCLET_RAY_AUTH_TOKEN:-}
      INCLET_TRAINER_MAX_BODY_BYTES:
      INCLET_TRAINER_CORS_ORIGINS:
      INCLET_TRAINER_LOG_LEVEL:
      INCLET_TRAINER_PUBLIC_DOCS:
    volumes:
      - runs:/data/runs
    ports:
      - "${INCLET_TRAINER_PUBLISH:-127.0.0.1:8100}:8100"
    # Ray's object store and SB3's subprocess environments live in shared memory.
    shm_size: "1gb"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8100/healthz', timeout=4)"]
      interval: 10s
      timeout: 5s
      retries: 6
      start_period: 60s
    # Stopping the trainer checkpoints and stops the runs of its local Ray (STOPPED, resumable); on the `ray`
    # profile's cluster they keep training and the restarted trainer finds them again.
    stop_grace_period: 60s
    restart: unless-stopped
    logging: *logging

  # A Ray cluster of one head and one worker container, on the trainer's image (its workers import the trainer's
  # code) and the runs volume (every node writes the run folders):
  #   INCLET_TRAINER_RAY_ADDRESS=ray-head:6379 docker compose --profile ray up --build
  # or `docker compose --env-file docker/ray.env up --build`. More workers: --scale ray-worker=N.
  # Token authentication is off by default on this internal network (no port is published); set
  # INCLET_RAY_AUTH_MODE=token and INCLET_RAY_AUTH_TOKEN to turn it on for every node and the trainer alike.
  ray-head:
    profiles: ["ray"]
    image: inclet-trainer:latest
    build:
      context: .
      dockerfile: services/trainer/Dockerfile
      args: *build-args
    entrypoint: ["ray", "start", "--head", "--port=6379", "--include-dashboard=false", "--block",
                 "--num-cpus=${INCLET_RAY_HEAD_CPUS:-0}"]
    environment:
      RAY_AUTH_MODE: ${INCLET_RAY_AUTH_MODE:-disabled}
      RAY_AUTH_TOKEN: ${INCLET_RAY_AUTH_TOKEN:-}
    volumes:
      - runs:/data/runs
    shm_size: "1gb"
    healthcheck:
      test: ["CMD", "ray", "health-check", "--address", "127.0.0.1:6379"]
      interval: 10s
      timeout: 8s
      retries: 6
      start_period: 30s
    restart: unless-stopped
    logging: *logging

  ray-worker:
    profiles: ["ray"]
    image: inclet-trainer:latest
    build:
      context: .
      dockerfile: services/trainer/Dockerfile
      args: *build-args
    entrypoint: ["ray", "start", "--address=ray-head:6379", "--block"]
    depends_on:
      ray-head:
        condition: service_healthy
    environment:
      RAY_AUTH_MODE: ${INCLET_RAY_AUTH_MODE:-disabled}
      RAY_AUTH_TOKEN: ${INCLET_RAY_AUTH_TOKEN:-}
    volumes:
      - runs:/data/runs
    shm_size: "1gb"
    restart: unless-stopped
    logging: *logging

  tensorboard:
    profiles: ["tensorboard"]
    image: inclet-trainer:latest
    build:
      context: .
      dockerfile: services/trainer/Dockerfile
      args: *build-args
    entrypoint: ["tensorboard", "--logdir", "/data/runs", "--host", "0.0.0.0", "--port", "6006"]
    volumes:
      - runs:/data/runs:ro
    ports:
      - "${INCLET_TENSORBOARD_PUBLISH:-127.0.0.1:6006}:6006"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:6006/', timeout=4)"]
      interval: 15s
      timeout: 5s
      retries: 4
      start_period: 30s
    restart: unless-stopped
    logging: *logging

volumes:
  redis-data:
  model-cache:
  runs:
