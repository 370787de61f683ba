# Prometheus recording and alert rules for the BIMRL learner's metrics
# (names: learner/src/metrics.rs). The one copy of these rules:
#   - Kubernetes: kustomization.yaml turns it into the ConfigMap
#     bimrl-prometheus-rules (key bimrl.rules.yaml) for your Prometheus to load;
#   - compose: deploy/compose.yaml mounts this file into its Prometheus.
# It lives here because kustomize reads no file outside its own folder.
# Checked by deploy/test-compose.sh with the image's promtool
# (`check rules`, `check config`, and `test rules` on
# deploy/prometheus/rules-test.yaml, which pins what each rule computes).
#
# The rules keep every label of the scraped series (job, instance and, under
# the kubernetes-pods job, namespace/pod), so several learners in one
# Prometheus stay apart. Only the learner exposes metrics; actors have no
# metrics endpoint.
groups:
  - name: bimrl.recording
    rules:
      # Frames/s consumed by training, from the counter (bimrl_learner_fps is
      # the trainer's own last measurement).
      - record: instance:bimrl_frames:rate1m
        expr: rate(bimrl_frames_total[1m])
      # Policy lag of trained tasks (versions between the acting and the
      # training weights): mean and 90th percentile over 5 minutes.
      - record: instance:bimrl_policy_lag:mean5m
        expr: rate(bimrl_policy_lag_sum[5m]) / rate(bimrl_policy_lag_count[5m])
      - record: instance:bimrl_policy_lag:p90_5m
        expr: histogram_quantile(0.9, rate(bimrl_policy_lag_bucket[5m]))
      # Share of the trajectories that passed validation but were dropped as
      # older than --max-policy-lag: stale / (accepted + stale). Rejected
      # (malformed) ones are not in it. NaN while no trajectory arrives.
      - record: instance:bimrl_trajectories_stale:ratio5m
        expr: >-
          rate(bimrl_trajectories_stale_total[5m])
          / (rate(bimrl_trajectories_accepted_total[5m]) + rate(bimrl_trajectories_stale_total[5m]))

  - name: bimrl.alerts
    rules:
      # No frame trained on for 5 minutes: the 1-minute rate has been 0 at
      # every evaluation for 5 minutes (also right after a start that never
      # gets going). Needs at least two scrapes a minute.
      - alert: BimrlNoProgress
        expr: rate(bimrl_frames_total[1m]) == 0
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "BIMRL learner {{ $labels.instance }} made no progress for 5 minutes"
          description: "bimrl_frames_total has not increased for 5 minutes. Check bimrl_actors_connected, bimrl_trajectories_rejected_total and the learner's log."
      - alert: BimrlNoActorsConnected
        expr: bimrl_actors_connected == 0
        for: 3m
        labels:
          severity: warning
        annotations:
          summary: "No actor connected to BIMRL learner {{ $labels.instance }} for 3 minutes"
          description: "Actors reconnect within seconds (back-off up to 10 s); for minutes without any, check that they run, the address and auth token they use, and the NetworkPolicy."
      # The two alerts above need the learner's series; this one fires when
      # there are none at all (learner down, not scraped, or finished).
      - alert: BimrlLearnerMetricsAbsent
        expr: absent(bimrl_frames_total)
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "No BIMRL learner metrics for 5 minutes"
          description: "No scraped series bimrl_frames_total: the learner is down, unreachable for Prometheus, or has finished its frame budget and exited."
