# Kustomize base for BIMRL: one learner (StatefulSet with a checkpoint volume),
# N actors (Deployment), their Services, config, auth Secret, disruption budget,
# network policy and Prometheus rules, all in namespace `bimrl`.
#
# Render:  kubectl kustomize deploy/k8s/overlays/local   (overlays are the
# Apply:   kubectl apply -k deploy/k8s/overlays/local    usual entry point)
# Check:   deploy/k8s/validate.sh
#
# The namespace itself is deliberately not part of this kustomization: create
# it once (`kubectl create namespace bimrl`). Otherwise `kubectl delete -k`
# would delete the namespace, and with it the learner's PersistentVolumeClaim
# and, under the usual Delete reclaim policy, every checkpoint of the run.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

namespace: bimrl

# On every object and pod template, but not in selectors: selectors are
# immutable, so they carry only the two labels that never change. Kustomize
# also writes these into the learner's volumeClaimTemplates, which are
# immutable on a live StatefulSet too: changing this list means deleting the
# StatefulSet with `--cascade=orphan` and applying again (the PVC stays).
labels:
  - pairs:
      app.kubernetes.io/part-of: bimrl
      app.kubernetes.io/managed-by: kustomize
    includeSelectors: false
    includeTemplates: true

resources:
  - learner-statefulset.yaml
  - learner-service.yaml
  - learner-pdb.yaml
  - learner-networkpolicy.yaml
  - actor-deployment.yaml

# The training config. Kustomize appends a hash of the content to the name and
# rewrites the references, so a config change rolls the learner.
configMapGenerator:
  - name: bimrl-config
    files:
      - bimrl.toml

  # The Prometheus recording and alert rules, from the same file the compose
  # cluster's Prometheus loads (it lives here because kustomize reads no file
  # outside this folder). A fixed name, without the content hash: nothing in
  # this kustomization mounts it, a Prometheus elsewhere refers to it by name
  # (or finds it by the label, as config-reloading sidecars do).
  - name: bimrl-prometheus-rules
    files:
      - bimrl.rules.yaml=prometheus-rules.yaml
    options:
      disableNameSuffixHash: true
      labels:
        bimrl.io/prometheus-rules: "true"

# The shared auth token (placeholder in auth.env: replace it). Same hashing
# as above: a new token rolls learner and actors together.
secretGenerator:
  - name: bimrl-auth
    envs:
      - auth.env
