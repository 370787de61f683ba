# The learner: the one process that owns and updates the policy.
#
# A StatefulSet rather than a Deployment because the learner owns persistent
# state (its run directory: checkpoints, resolved config) and must never run
# twice at once. The StatefulSet starts a replacement learner-0 only after the
# old pod is gone, and its volumeClaimTemplate hands the same
# PersistentVolumeClaim (run-learner-0) to every incarnation, so `--resume`
# picks up the last checkpoint after a crash, a node loss or a rollout.
#
# Scaling the learner is not a thing: replicas stays 1 (a second replica
# would be a second, independent run with its own volume). Scale actors instead.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: learner
  labels:
    app.kubernetes.io/name: bimrl
    app.kubernetes.io/component: learner
spec:
  replicas: 1
  # The headless Service that gives the pod its stable DNS name
  # (learner-0.learner-headless); see learner-service.yaml.
  serviceName: learner-headless
  updateStrategy:
    type: RollingUpdate
  # Keep checkpoints when the StatefulSet is deleted or scaled to 0; delete the
  # PVC by hand to start a run from scratch.
  persistentVolumeClaimRetentionPolicy:
    whenDeleted: Retain
    whenScaled: Retain
  selector:
    matchLabels:
      app.kubernetes.io/name: bimrl
      app.kubernetes.io/component: learner
  template:
    metadata:
      labels:
        app.kubernetes.io/name: bimrl
        app.kubernetes.io/component: learner
      annotations:
        # Picked up by the common Prometheus `kubernetes-pods` scrape job
        # (no ServiceMonitor or other operator CRD needed); the recording and
        # alert rules are the ConfigMap bimrl-prometheus-rules. Only here, not
        # also on the Service: Prometheus setups that run both the pods and
        # the service-endpoints jobs would scrape the learner twice. A scraper
        # must also be let through the NetworkPolicy (label its pod or
        # namespace `bimrl.io/metrics-scraper: "true"`). check_manifests.py
        # checks that the port is the container's metrics port.
        prometheus.io/scrape: "true"
        prometheus.io/port: "9090"
        prometheus.io/path: /metrics
    spec:
      # On SIGTERM the learner writes a final checkpoint into --run-dir before
      # exiting; that takes up to ~120 s for a large model on a slow volume.
      # 150 s leaves 30 s of headroom before the kubelet sends SIGKILL. The
      # binary is PID 1 in the container (exec-form ENTRYPOINT), so it gets the
      # SIGTERM itself.
      terminationGracePeriodSeconds: 150
      # The learner never talks to the Kubernetes API, and the Service env
      # variables (LEARNER_PORT=tcp://...) would only be noise next to our own
      # BIMRL_* variables.
      automountServiceAccountToken: false
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        # Makes the run volume group-writable for uid 10001; OnRootMismatch
        # skips the recursive chown on restarts when it is already right.
        fsGroup: 10001
        fsGroupChangePolicy: OnRootMismatch
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: learner
          image: bimrl/learner:0.1.0
          # Knobs that overlays change are environment variables expanded
          # into the arguments ($(VAR)), because a patch can replace an env
          # entry by name but can only address arguments by position.
          args:
            - --port=50051
            - --metrics-port=9090
            - --config=/etc/bimrl/bimrl.toml
            - --run-dir=/var/lib/bimrl/run
            # Resume from the newest checkpoint in --run-dir when there is
            # one, so that a restarted pod continues the run.
            - --resume
            - --device=$(BIMRL_DEVICE)
          env:
            - name: BIMRL_DEVICE
              value: cpu
            # Read by the learner from the environment (never put the token
            # on the command line, where `ps` and the pod spec show it).
            - name: BIMRL_AUTH_TOKEN
              valueFrom:
                secretKeyRef:
                  name: bimrl-auth
                  key: BIMRL_AUTH_TOKEN
            # libtorch intra-op threads follow the CPU limit (rounded up).
            - name: OMP_NUM_THREADS
              valueFrom:
                resourceFieldRef:
                  containerName: learner
                  resource: limits.cpu
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: metrics
              containerPort: 9090
              protocol: TCP
          # Native gRPC probes (grpc.health.v1, stable since Kubernetes 1.27).
          # They speak plaintext and send no metadata: the health service must
          # be exempt from the auth-token check, and with --tls-cert set these
          # must become tcpSocket probes (kubelet gRPC probes have no TLS).
          #
          # Startup: loading libtorch and a checkpoint may take minutes; allow
          # 5 minutes before liveness takes over.
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 10
            failureThreshold: 30
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          # Restart only after 2 minutes of no answer: a restart costs the
          # work done since the last checkpoint.
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 20
            timeoutSeconds: 5
            failureThreshold: 6
          resources:
            requests:
              cpu: "4"
              memory: 8Gi
            limits:
              cpu: "8"
              memory: 16Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: run
              mountPath: /var/lib/bimrl/run
            - name: config
              mountPath: /etc/bimrl
              readOnly: true
            # The root file system is read-only; libtorch and the checkpoint
            # writer may still want a scratch folder.
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: config
          configMap:
            name: bimrl-config
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
  volumeClaimTemplates:
    - metadata:
        name: run
        labels:
          app.kubernetes.io/name: bimrl
          app.kubernetes.io/component: learner
      spec:
        # One writer, so ReadWriteOnce on the cluster's default StorageClass.
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 20Gi
