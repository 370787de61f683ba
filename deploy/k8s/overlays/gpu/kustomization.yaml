# GPU overlay: the learner trains on one NVIDIA GPU; actors stay on CPU nodes
# (they run small batched forward passes, which a GPU would not speed up
# enough to pay for one per actor).
#
#   kubectl apply -k deploy/k8s/overlays/gpu
#
# Needs the NVIDIA device plugin (or GPU Operator) on the cluster, which
# advertises `nvidia.com/gpu` and mounts the driver libraries (libcuda) into
# the container; the image brings the CUDA runtime libraries from the PyTorch
# wheel (deploy/docker/stage.sh --variant cuda).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization

resources:
  - ../../base

images:
  # The learner image built on the CUDA staging (see deploy/README.md).
  - name: bimrl/learner
    newTag: 0.1.0-cuda

patches:
  - path: learner-gpu.yaml
