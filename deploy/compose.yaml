# BIMRL on one machine: one learner, N actors (`--scale actor=N`), and a
# Prometheus that scrapes the learner and evaluates the BIMRL rules.
#
#   cp deploy/compose.env.example deploy/compose.env    # then set a real token
#   deploy/docker/stage.sh                              # build context: docker/stage/cpu
#   docker compose -f deploy/compose.yaml up -d --build --scale actor=4
#   (docker-compose 1.29: `docker-compose -f deploy/compose.yaml ...`, same subcommands)
#
# Written for both Compose v2 and docker-compose 1.29 (Compose Spec without
# `name:`, `develop:` or other post-1.29 keys). Everything a run changes is an
# environment variable with a default (from the shell or deploy/.env):
#
#   BIMRL_BASE_IMAGE     base image of all three images (debian:bookworm-slim; without a
#                        registry: bimrl/debian-base:bookworm from base-image/build-base.sh)
#   BIMRL_IMAGE_TAG      tag of bimrl/learner, bimrl/actor and bimrl/prometheus (local)
#   BIMRL_STAGE_DIR      build context made by docker/stage.sh (docker/stage/cpu)
#   BIMRL_ENV_FILE       env file with BIMRL_AUTH_TOKEN (compose.env)
#   BIMRL_CONFIG         learner config TOML mounted at /etc/bimrl/bimrl.toml
#                        (../configs/bimrl.toml: BIMRL on MiniGrid-MultiRoom-N4-S5-v1)
#   BIMRL_DEVICE         learner --device (cpu)
#   BIMRL_METRICS_PORT   host port of the metrics endpoint, bound to 127.0.0.1 only (9090)
#   BIMRL_NUM_ENVS       env slots per actor (16)
#   BIMRL_ACTOR_THREADS  sampler threads per actor (1)
#   BIMRL_HEALTH_INTERVAL  learner health-check interval (10s)
#   BIMRL_PROMETHEUS_PORT  host port of Prometheus's web UI and API, bound to
#                        127.0.0.1 only (9091)
#   BIMRL_SCRAPE_INTERVAL  Prometheus's scrape and rule-evaluation interval
#                        (empty: prometheus/prometheus.yml's 15s)
#
# Relative paths are relative to this folder.

x-build: &build
  context: ${BIMRL_STAGE_DIR:-docker/stage/cpu}
  # Relative to the context; the Dockerfile lives outside it on purpose
  # (the context holds only what the images contain).
  dockerfile: ${BIMRL_DOCKERFILE:-../../Dockerfile}
  args:
    BASE_IMAGE: ${BIMRL_BASE_IMAGE:-debian:bookworm-slim}

services:
  learner:
    image: bimrl/learner:${BIMRL_IMAGE_TAG:-local}
    build:
      <<: *build
      target: learner
    # A fixed hostname: actors dial http://learner:50051 (the service name,
    # which Compose's network DNS resolves too).
    hostname: learner
    command:
      - --port=50051
      - --metrics-port=9090
      - --config=/etc/bimrl/bimrl.toml
      - --run-dir=/var/lib/bimrl/run
      # Continue from the newest checkpoint on the volume (fresh if none).
      - --resume
      - --device=${BIMRL_DEVICE:-cpu}
    env_file: ${BIMRL_ENV_FILE:-compose.env}
    environment:
      RUST_LOG: ${BIMRL_LOG:-info}
    volumes:
      # Checkpoints, metrics and the resolved config: survive `down` / `up`;
      # `down -v` deletes them.
      - learner-run:/var/lib/bimrl/run
      - ${BIMRL_CONFIG:-../configs/bimrl.toml}:/etc/bimrl/bimrl.toml:ro
    ports:
      # Prometheus text metrics for this host only. gRPC (50051) stays on the
      # compose network; publish it (e.g. "50051:50051", with TLS) for actors
      # on other hosts.
      - 127.0.0.1:${BIMRL_METRICS_PORT:-9090}:9090
    healthcheck:
      # The learner binary's own grpc.health.v1 probe (the image has no other
      # client): exit 0 when SERVING.
      test: ["CMD", "/opt/bimrl/bin/learner", "--health-check", "http://127.0.0.1:50051"]
      interval: ${BIMRL_HEALTH_INTERVAL:-10s}
      timeout: 5s
      retries: 3
      start_period: 60s
    # SIGTERM makes the learner finish its update and write a checkpoint;
    # the default 10 s would SIGKILL it mid-write.
    stop_grace_period: 150s
    # Restart after a crash (it resumes from its checkpoint), but not after it
    # finished its frame budget and exited 0.
    restart: on-failure
    read_only: true
    tmpfs:
      - /tmp

  actor:
    image: bimrl/actor:${BIMRL_IMAGE_TAG:-local}
    build:
      <<: *build
      target: actor
    # No container_name, hostname or host ports: `--scale actor=N` makes N
    # of these. Each actor's id is its container hostname + pid, so its
    # seeds differ from the others'.
    command:
      - --learner-addr=http://learner:50051
      - --num-envs=${BIMRL_NUM_ENVS:-16}
      - --threads=${BIMRL_ACTOR_THREADS:-1}
    env_file: ${BIMRL_ENV_FILE:-compose.env}
    environment:
      RUST_LOG: ${BIMRL_LOG:-info}
      OMP_NUM_THREADS: ${BIMRL_ACTOR_THREADS:-1}
    # Actors reconnect by themselves when the learner goes away; they only
    # need to be started after it is up.
    depends_on:
      learner:
        condition: service_healthy
    # On SIGTERM the actor drops the round in play (within one step) and
    # closes its streams; 30 s is plenty.
    stop_grace_period: 30s
    restart: unless-stopped
    read_only: true
    tmpfs:
      - /tmp

  # Prometheus 2.42 from Debian's package (prometheus/Dockerfile), scraping
  # learner:9090 (prometheus/prometheus.yml) and evaluating the recording and
  # alert rules of k8s/base/prometheus-rules.yaml (the one copy, also the
  # Kubernetes ConfigMap). Actors expose no metrics, so they are not scraped.
  prometheus:
    image: bimrl/prometheus:${BIMRL_IMAGE_TAG:-local}
    build:
      context: prometheus
      args:
        BASE_IMAGE: ${BIMRL_BASE_IMAGE:-debian:bookworm-slim}
    environment:
      # Empty: the intervals in prometheus.yml (15s).
      BIMRL_SCRAPE_INTERVAL: ${BIMRL_SCRAPE_INTERVAL:-}
    volumes:
      # The TSDB (15 days by default): survives `down` / `up`; `down -v`
      # deletes it.
      - prometheus-data:/var/lib/prometheus/metrics2
      - ./prometheus/prometheus.yml:/etc/bimrl/prometheus/prometheus.yml:ro
      - ./k8s/base/prometheus-rules.yaml:/etc/bimrl/prometheus/rules/bimrl.yaml:ro
    ports:
      # Web UI and HTTP API for this host only.
      - 127.0.0.1:${BIMRL_PROMETHEUS_PORT:-9091}:9090
    healthcheck:
      # The entry point asks /-/ready (the image has no HTTP client).
      test: ["CMD", "/usr/local/bin/bimrl-prometheus", "--health-check"]
      interval: ${BIMRL_HEALTH_INTERVAL:-10s}
      timeout: 5s
      retries: 3
      start_period: 30s
    # No depends_on: the learner target shows as down until the learner
    # answers, and a learner restart is visible as a gap, not a restart here.
    restart: unless-stopped
    read_only: true
    tmpfs:
      - /tmp

volumes:
  learner-run:
  prometheus-data:
