# Local learner: images loaded into the node (kind load / minikube image
# load) rather than pulled, and resources a laptop can grant.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: learner
spec:
  template:
    spec:
      containers:
        - name: learner
          imagePullPolicy: IfNotPresent
          resources:
            requests:
              cpu: 500m
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 4Gi
