# Local overlay: a laptop-sized run on kind or minikube.
#
#   docker build ... -t bimrl/learner:local -t bimrl/actor:local   (deploy/README.md)
#   kind load docker-image bimrl/learner:local bimrl/actor:local   (kind), or
#   minikube image load bimrl/learner:local bimrl/actor:local     (minikube)
#   kubectl apply -k deploy/k8s/overlays/local
#
# Differences from the base: images tagged `local` and never pulled when
# present, 2 actors, small CPU/memory requests, a 2 GiB run volume and a short
# training budget.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

resources:
  - ../../base

images:
  - name: bimrl/learner
    newTag: local
  - name: bimrl/actor
    newTag: local

replicas:
  - name: actor
    count: 2

patches:
  - path: learner-local.yaml
  - path: actor-local.yaml
  # Arguments and volumeClaimTemplates are lists without a merge key, so these
  # two edits are JSON patches: append one argument, resize the run volume.
  - target:
      group: apps
      version: v1
      kind: StatefulSet
      name: learner
    patch: |-
      - op: add
        path: /spec/template/spec/containers/0/args/-
        value: --max-frames=2000000
      - op: replace
        path: /spec/volumeClaimTemplates/0/spec/resources/requests/storage
        value: 2Gi
