# Learner on a GPU node with `--device cuda`.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: learner
spec:
  template:
    spec:
      # Set by NVIDIA GPU Feature Discovery (part of the GPU Operator). Other
      # clusters label GPU nodes differently: GKE uses
      # cloud.google.com/gke-accelerator, EKS node groups often a custom label.
      nodeSelector:
        nvidia.com/gpu.present: "true"
      # GPU node pools are commonly tainted so that only GPU work lands there.
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      containers:
        - name: learner
          env:
            - name: BIMRL_DEVICE
              value: cuda
            # What the NVIDIA container runtime mounts: CUDA compute and
            # nvidia-smi, nothing for graphics or video.
            - name: NVIDIA_DRIVER_CAPABILITIES
              value: compute,utility
          # Extended resources come in whole units, with requests equal to
          # limits. CPU as in the base (batching trajectories and the gRPC
          # service stay on the CPU); twice the host memory, for the CUDA
          # context and the pinned buffers that feed the GPU.
          resources:
            requests:
              cpu: "4"
              memory: 16Gi
              nvidia.com/gpu: 1
            limits:
              cpu: "8"
              memory: 32Gi
              nvidia.com/gpu: 1
