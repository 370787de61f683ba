# Actors: stateless rollout workers. Each runs --num-envs MiniGrid envs with
# its own copy of the policy, streams trajectories to the learner over gRPC
# and receives new weights on the same connection.
#
# Throughput scales with the number of actors:
#   kubectl -n bimrl scale deployment/actor --replicas=16
# (or `replicas:` in an overlay). Actors may come and go at any time; the
# learner counts connected actors in bimrl_actors_connected and drops
# trajectories older than --max-policy-lag.
#
# There are no probes: an actor serves nothing, and it reconnects to the
# learner by itself; a crashed actor is restarted by its exit status.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: actor
  labels:
    app.kubernetes.io/name: bimrl
    app.kubernetes.io/component: actor
spec:
  replicas: 4
  revisionHistoryLimit: 3
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 25%
      maxUnavailable: 25%
  selector:
    matchLabels:
      app.kubernetes.io/name: bimrl
      app.kubernetes.io/component: actor
  template:
    metadata:
      labels:
        # These two labels are also what the learner's NetworkPolicy admits.
        app.kubernetes.io/name: bimrl
        app.kubernetes.io/component: actor
    spec:
      # An actor loses at most one unfinished unroll when it stops.
      terminationGracePeriodSeconds: 30
      automountServiceAccountToken: false
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      # Spread actors over nodes when there is room, but never refuse to
      # schedule because of it.
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: bimrl
              app.kubernetes.io/component: actor
      containers:
        - name: actor
          image: bimrl/actor:0.1.0
          # As for the learner, overlay knobs are env variables expanded into
          # the arguments, so that patches can address them by name.
          args:
            - --learner-addr=$(BIMRL_LEARNER_ADDR)
            - --num-envs=$(BIMRL_NUM_ENVS)
            - --threads=$(BIMRL_THREADS)
          env:
            # The ClusterIP Service `learner` in this namespace. A short name
            # keeps working when an overlay changes the namespace; an overlay
            # that renames the Service (namePrefix) must change this too.
            - name: BIMRL_LEARNER_ADDR
              value: http://learner:50051
            - name: BIMRL_NUM_ENVS
              value: "16"
            # Sampler threads follow the CPU limit (rounded up to a whole CPU).
            - name: BIMRL_THREADS
              valueFrom:
                resourceFieldRef:
                  containerName: actor
                  resource: limits.cpu
            # The actor parallelises with --threads; one libtorch intra-op
            # thread each avoids oversubscribing the CPU limit.
            - name: OMP_NUM_THREADS
              value: "1"
            - name: BIMRL_AUTH_TOKEN
              valueFrom:
                secretKeyRef:
                  name: bimrl-auth
                  key: BIMRL_AUTH_TOKEN
          # Requests equal limits: an actor is CPU-bound, and a fixed share
          # makes per-actor throughput (and --threads) predictable.
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              cpu: "2"
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
