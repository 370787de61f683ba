# Prometheus of the compose cluster (deploy/compose.yaml, service `prometheus`).
# Mounted read-only at /etc/bimrl/prometheus/prometheus.yml; the rules come
# from deploy/k8s/base/prometheus-rules.yaml (the one copy, shared with the
# Kubernetes ConfigMap), mounted at the path below.
#
# BIMRL_SCRAPE_INTERVAL (compose) replaces the three global durations below
# in a copy of this file (the image's entry point does it: Prometheus 2.42
# expands no variables here), so they must stay at this indentation.
global:
  scrape_interval: 15s
  scrape_timeout: 10s
  evaluation_interval: 15s

rule_files:
  - /etc/bimrl/prometheus/rules/bimrl.yaml

# No Alertmanager: alerts show on the web UI's Alerts page and at
# /api/v1/alerts, and notify nobody. Add an `alerting:` section to send them.

scrape_configs:
  # The learner's Prometheus text endpoint: --metrics-port=9090 inside its
  # container, `learner` on the compose network. Actors expose no metrics.
  - job_name: bimrl-learner
    metrics_path: /metrics
    static_configs:
      - targets: ["learner:9090"]
