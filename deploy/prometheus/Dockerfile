# Prometheus for the compose cluster (deploy/compose.yaml, service
# `prometheus`): Debian 12's own `prometheus` package (2.42, with promtool),
# installed from the Debian mirrors, on the same base image as the BIMRL
# images, so no container registry is needed:
#
#   docker build --build-arg BASE_IMAGE=bimrl/debian-base:bookworm \
#       -t bimrl/prometheus:local deploy/prometheus
#
# The image holds no config: compose mounts prometheus.yml (this folder) and
# the rules (deploy/k8s/base/prometheus-rules.yaml) read-only under
# /etc/bimrl/prometheus. Same builder constraints as deploy/docker/Dockerfile
# (no `# syntax=` line, no COPY --chmod: entrypoint.sh is committed
# executable).

ARG BASE_IMAGE=debian:bookworm-slim
FROM ${BASE_IMAGE}

# Recommends (node exporter, ...) are left out. The libjs-moment-timezone
# dependency of the classic web UI carries 212 MB of raw time-zone JSON in
# data/ that nothing loads (the UI uses moment-timezone-with-data.min.js):
# dpkg never unpacks it (same mechanism as the base image's doc exclusions).
RUN printf 'path-exclude /usr/share/javascript/moment-timezone/data/*\n' \
        >/etc/dpkg/dpkg.cfg.d/bimrl-prometheus \
 && apt-get update -qq \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends prometheus >/dev/null \
 && rm -rf /var/lib/apt/lists/* \
 && prometheus --version 2>&1 | head -n 1 \
 && install -d -o prometheus -g prometheus /var/lib/prometheus/metrics2

COPY entrypoint.sh /usr/local/bin/bimrl-prometheus

# The package's system account; /var/lib/prometheus/metrics2 is its own, and
# a fresh named volume mounted there inherits that ownership.
USER prometheus
WORKDIR /var/lib/prometheus
EXPOSE 9090
ENTRYPOINT ["/usr/local/bin/bimrl-prometheus"]
LABEL org.opencontainers.image.title="bimrl-prometheus" \
      org.opencontainers.image.description="Prometheus 2.42 from Debian 12 for the BIMRL compose cluster"
