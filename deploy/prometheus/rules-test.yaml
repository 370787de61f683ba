# Unit tests of deploy/k8s/base/prometheus-rules.yaml, run by
# deploy/test-compose.sh inside the bimrl/prometheus image:
#   promtool test rules deploy/prometheus/rules-test.yaml
# Synthetic series, one sample every 15 s; `a+bxN` is a, a+b, ... (N+1 values).
rule_files:
  - ../k8s/base/prometheus-rules.yaml

evaluation_interval: 15s

tests:
  # A healthy learner: 100 frames/s, 2 actors, 0.2 accepted + 0.0667 stale
  # trajectories/s, every trained task 2 versions old.
  - interval: 15s
    input_series:
      - series: 'bimrl_frames_total{job="bimrl-learner",instance="learner:9090"}'
        values: '0+1500x40'
      - series: 'bimrl_actors_connected{job="bimrl-learner",instance="learner:9090"}'
        values: '2x40'
      - series: 'bimrl_trajectories_accepted_total{job="bimrl-learner",instance="learner:9090"}'
        values: '0+3x40'
      - series: 'bimrl_trajectories_stale_total{job="bimrl-learner",instance="learner:9090"}'
        values: '0+1x40'
      - series: 'bimrl_policy_lag_sum{job="bimrl-learner",instance="learner:9090"}'
        values: '0+6x40'
      - series: 'bimrl_policy_lag_count{job="bimrl-learner",instance="learner:9090"}'
        values: '0+3x40'
      - series: 'bimrl_policy_lag_bucket{job="bimrl-learner",instance="learner:9090",le="1"}'
        values: '0x40'
      - series: 'bimrl_policy_lag_bucket{job="bimrl-learner",instance="learner:9090",le="2"}'
        values: '0+3x40'
      - series: 'bimrl_policy_lag_bucket{job="bimrl-learner",instance="learner:9090",le="3"}'
        values: '0+3x40'
      - series: 'bimrl_policy_lag_bucket{job="bimrl-learner",instance="learner:9090",le="+Inf"}'
        values: '0+3x40'
    promql_expr_test:
      - expr: instance:bimrl_frames:rate1m
        eval_time: 8m
        exp_samples:
          - labels: 'instance:bimrl_frames:rate1m{job="bimrl-learner",instance="learner:9090"}'
            value: 100
      - expr: instance:bimrl_policy_lag:mean5m
        eval_time: 8m
        exp_samples:
          - labels: 'instance:bimrl_policy_lag:mean5m{job="bimrl-learner",instance="learner:9090"}'
            value: 2
      # All tasks in the (1, 2] bucket: the 90th percentile interpolates to 1.9.
      - expr: instance:bimrl_policy_lag:p90_5m
        eval_time: 8m
        exp_samples:
          - labels: 'instance:bimrl_policy_lag:p90_5m{job="bimrl-learner",instance="learner:9090"}'
            value: 1.9
      - expr: instance:bimrl_trajectories_stale:ratio5m
        eval_time: 8m
        exp_samples:
          - labels: 'instance:bimrl_trajectories_stale:ratio5m{job="bimrl-learner",instance="learner:9090"}'
            value: 0.25
    alert_rule_test:
      - eval_time: 10m
        alertname: BimrlNoProgress
        exp_alerts: []
      - eval_time: 10m
        alertname: BimrlNoActorsConnected
        exp_alerts: []
      - eval_time: 10m
        alertname: BimrlLearnerMetricsAbsent
        exp_alerts: []

  # Training stops at 2.5 min (the counter stays at 15000); the last actor
  # leaves at the same time.
  - interval: 15s
    input_series:
      - series: 'bimrl_frames_total{job="bimrl-learner",instance="learner:9090"}'
        values: '0+1500x10 15000x30'
      - series: 'bimrl_actors_connected{job="bimrl-learner",instance="learner:9090"}'
        values: '2x10 0x30'
    alert_rule_test:
      # The 1-minute rate is 0 from 3.5 min on: pending, not yet firing.
      - eval_time: 7m
        alertname: BimrlNoProgress
        exp_alerts: []
      - eval_time: 9m
        alertname: BimrlNoProgress
        exp_alerts:
          - exp_labels:
              severity: warning
              job: bimrl-learner
              instance: learner:9090
            exp_annotations:
              summary: "BIMRL learner learner:9090 made no progress for 5 minutes"
              description: "bimrl_frames_total has not increased for 5 minutes. Check bimrl_actors_connected, bimrl_trajectories_rejected_total and the learner's log."
      # 0 actors from 2.5 min on: firing after 3 more minutes.
      - eval_time: 5m
        alertname: BimrlNoActorsConnected
        exp_alerts: []
      - eval_time: 6m
        alertname: BimrlNoActorsConnected
        exp_alerts:
          - exp_labels:
              severity: warning
              job: bimrl-learner
              instance: learner:9090
            exp_annotations:
              summary: "No actor connected to BIMRL learner learner:9090 for 3 minutes"
              description: "Actors reconnect within seconds (back-off up to 10 s); for minutes without any, check that they run, the address and auth token they use, and the NetworkPolicy."

  # A learner that never trains: no alert before 5 minutes, one after.
  - interval: 15s
    input_series:
      - series: 'bimrl_frames_total{job="bimrl-learner",instance="learner:9090"}'
        values: '0x40'
    alert_rule_test:
      - eval_time: 4m30s
        alertname: BimrlNoProgress
        exp_alerts: []
      - eval_time: 6m
        alertname: BimrlNoProgress
        exp_alerts:
          - exp_labels:
              severity: warning
              job: bimrl-learner
              instance: learner:9090
            exp_annotations:
              summary: "BIMRL learner learner:9090 made no progress for 5 minutes"
              description: "bimrl_frames_total has not increased for 5 minutes. Check bimrl_actors_connected, bimrl_trajectories_rejected_total and the learner's log."

  # No learner series at all (never scraped, or gone).
  - interval: 15s
    input_series:
      - series: 'up{job="bimrl-learner",instance="learner:9090"}'
        values: '0x40'
    alert_rule_test:
      - eval_time: 4m
        alertname: BimrlLearnerMetricsAbsent
        exp_alerts: []
      - eval_time: 6m
        alertname: BimrlLearnerMetricsAbsent
        exp_alerts:
          - exp_labels:
              severity: critical
            exp_annotations:
              summary: "No BIMRL learner metrics for 5 minutes"
              description: "No scraped series bimrl_frames_total: the learner is down, unreachable for Prometheus, or has finished its frame budget and exited."
