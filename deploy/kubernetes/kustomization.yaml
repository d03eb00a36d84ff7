# The sylva farm for `kubectl apply -k deploy/kubernetes` (or as a base of your own overlay).
# Create the Secrets first (docs/deploy.md): sylva-tokens, sylva-tls, sylva-ca.
# The namespace is spelled out in every file and in the KEDA scaler address; do not override it
# here without changing those too.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - namespace.yaml
  - coordinator.yaml
  - coordinator-service.yaml
  - pdb.yaml
  # GPU workers and their autoscaling (KEDA must be installed for the ScaledObject).
  - workers-gpu.yaml
  - keda-scaledobject.yaml
  # CPU workers, beside or instead of the GPU ones (a cluster without GPUs):
  # - workers-cpu.yaml
  # - keda-scaledobject-cpu.yaml
# Your registry's images (docs/deploy.md, "Build and push the images"):
# images:
#   - name: sylva
#     newName: registry.example.com/sylva
#     newTag: "0.1.0"
#   - name: sylva-gpu
#     newName: registry.example.com/sylva-gpu
#     newTag: "0.1.0"
