# Admits to the learner only:
#   - actor pods of this namespace, to the gRPC port 50051;
#   - metrics scrapers, to the metrics port 9090: a pod labelled
#     `bimrl.io/metrics-scraper: "true"` in any namespace, or any pod of a
#     namespace labelled so (e.g. `kubectl label ns monitoring
#     bimrl.io/metrics-scraper=true`).
# Everything else that reaches the learner pod is dropped. Egress is not
# restricted (the learner only answers).
#
# The pod label is a namespace-local trust: whoever can create pods here can
# label one as an actor, so the auth token still guards the gRPC API.
# Kubelet probes come from the node, which mainstream CNIs (Calico, Cilium)
# let through regardless of this policy. The policy is enforced only where the
# cluster's CNI implements NetworkPolicy (minikube with Calico or Cilium does;
# some kind and minikube defaults do not).
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: learner-ingress
  labels:
    app.kubernetes.io/name: bimrl
    app.kubernetes.io/component: learner
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: bimrl
      app.kubernetes.io/component: learner
  policyTypes:
    - Ingress
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/name: bimrl
              app.kubernetes.io/component: actor
      ports:
        - protocol: TCP
          port: 50051
    - from:
        # A labelled scraper pod in any namespace (both selectors in one
        # entry: namespace AND pod must match).
        - namespaceSelector: {}
          podSelector:
            matchLabels:
              bimrl.io/metrics-scraper: "true"
        # Any pod of a labelled namespace.
        - namespaceSelector:
            matchLabels:
              bimrl.io/metrics-scraper: "true"
      ports:
        - protocol: TCP
          port: 9090
