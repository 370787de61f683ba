# Keeps voluntary disruptions (node drains, cluster autoscaler scale-downs)
# from evicting the learner behind the operator's back. With one replica,
# maxUnavailable: 0 means a drain waits until someone deletes learner-0 on
# purpose (`kubectl delete pod learner-0`: it checkpoints on SIGTERM and the
# StatefulSet brings it back elsewhere with --resume). Deleting a pod is not
# an eviction, so the budget never blocks that.
#
# unhealthyPodEvictionPolicy: AlwaysAllow lets a drain evict a learner that is
# not Ready anyway (crash-looping, stuck in startup), so a broken pod cannot
# pin a node.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: learner
  labels:
    app.kubernetes.io/name: bimrl
    app.kubernetes.io/component: learner
spec:
  maxUnavailable: 0
  unhealthyPodEvictionPolicy: AlwaysAllow
  selector:
    matchLabels:
      app.kubernetes.io/name: bimrl
      app.kubernetes.io/component: learner
