# Local actors: fewer envs each and one CPU, so that two actors and the
# learner fit on a laptop next to the cluster itself.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: actor
spec:
  template:
    spec:
      containers:
        - name: actor
          imagePullPolicy: IfNotPresent
          env:
            - name: BIMRL_NUM_ENVS
              value: "4"
          resources:
            requests:
              cpu: 250m
              memory: 512Mi
            limits:
              cpu: "1"
              memory: 1Gi
