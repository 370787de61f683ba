#!/bin/bash
# Entry point of the bimrl/prometheus image (deploy/prometheus/Dockerfile).
#
#   bimrl-prometheus [PROMETHEUS_FLAG...]   exec prometheus (PID 1: SIGTERM reaches it)
#   bimrl-prometheus --health-check         print READY and exit 0 when
#                                           http://127.0.0.1:9090/-/ready answers 200
#
# The config is BIMRL_PROMETHEUS_CONFIG (default
# /etc/bimrl/prometheus/prometheus.yml, mounted by compose.yaml), used as it is
# unless BIMRL_SCRAPE_INTERVAL is set (e.g. 5s): then a copy in /tmp gets that
# value as its global scrape_interval, evaluation_interval and scrape_timeout
# (Prometheus refuses a timeout above the interval, and 2.42 expands no
# environment variables in its config).
# The TSDB lives in /var/lib/prometheus/metrics2 (a volume in compose).
set -euo pipefail

if [[ ${1:-} == --health-check ]]; then
    # The image has no HTTP client; bash's /dev/tcp is enough for one GET.
    { exec 3<>/dev/tcp/127.0.0.1/9090; } 2>/dev/null || { echo "UNREACHABLE: 127.0.0.1:9090"; exit 1; }
    printf 'GET /-/ready HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n' >&3
    status=""
    IFS= read -r -t 3 status <&3 || true
    status=${status%$'\r'}
    if [[ $status =~ ^HTTP/1\.[01]\ 200 ]]; then
        echo READY
        exit 0
    fi
    echo "NOT READY: ${status:-no answer}"
    exit 1
fi

config=${BIMRL_PROMETHEUS_CONFIG:-/etc/bimrl/prometheus/prometheus.yml}
interval=${BIMRL_SCRAPE_INTERVAL:-}
if [[ -n $interval ]]; then
    [[ $interval =~ ^([0-9]+(ms|s|m|h|d|w|y))+$ ]] ||
        { echo "bimrl-prometheus: BIMRL_SCRAPE_INTERVAL=$interval is no Prometheus duration (e.g. 5s, 1m)" >&2; exit 64; }
    rendered=/tmp/prometheus.yml
    sed -E "s/^(  (scrape_interval|scrape_timeout|evaluation_interval):).*/\\1 $interval/" "$config" >"$rendered"
    n=$(grep -cE "^  (scrape_interval|scrape_timeout|evaluation_interval): $interval\$" "$rendered" || true)
    ((n == 3)) || {
        echo "bimrl-prometheus: $config lacks the three global durations at two spaces' indentation; cannot apply BIMRL_SCRAPE_INTERVAL" >&2
        exit 65
    }
    echo "bimrl-prometheus: scrape and evaluation interval $interval ($rendered from $config)" >&2
    config=$rendered
fi

exec /usr/bin/prometheus \
    --config.file="$config" \
    --storage.tsdb.path=/var/lib/prometheus/metrics2 \
    --web.listen-address=0.0.0.0:9090 \
    --web.console.templates=/etc/prometheus/consoles \
    --web.console.libraries=/etc/prometheus/console_libraries \
    "$@"
