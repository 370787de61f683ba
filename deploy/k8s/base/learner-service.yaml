# Two Services select the learner pod.
#
# `learner` (ClusterIP) is what actors dial (http://learner:50051) and what
# scrapers read (learner:9090/metrics). A virtual IP is right here: there is
# exactly one learner, and actors reconnect to the same name when it moves.
# Neither Service carries prometheus.io/* annotations: the pod template does
# (learner-statefulset.yaml), and both would mean two scrapes of one learner.
#
# `learner-headless` is the StatefulSet's governing Service (spec.serviceName):
# it gives the pod the stable DNS name learner-0.learner-headless.<namespace>.
# It publishes the pod's address even before the pod is ready, so that the
# name resolves during a long startup (for a debug pod, say); actors use
# `learner`, which routes only to a ready pod.
apiVersion: v1
kind: Service
metadata:
  name: learner
  labels:
    app.kubernetes.io/name: bimrl
    app.kubernetes.io/component: learner
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: bimrl
    app.kubernetes.io/component: learner
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      # gRPC over cleartext HTTP/2 (h2c); with TLS turned on this is plain TCP.
      appProtocol: kubernetes.io/h2c
    - name: metrics
      port: 9090
      targetPort: metrics
      protocol: TCP
      appProtocol: http
---
apiVersion: v1
kind: Service
metadata:
  name: learner-headless
  labels:
    app.kubernetes.io/name: bimrl
    app.kubernetes.io/component: learner
spec:
  clusterIP: None
  publishNotReadyAddresses: true
  selector:
    app.kubernetes.io/name: bimrl
    app.kubernetes.io/component: learner
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
    - name: metrics
      port: 9090
      targetPort: metrics
      protocol: TCP
