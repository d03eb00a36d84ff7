# The namespace every sylva object lives in. The KEDA trigger's scaler address
# (keda-scaledobject*.yaml) and the workers' coordinator URL name it: change them together.
apiVersion: v1
kind: Namespace
metadata:
  name: sylva
  labels:
    app.kubernetes.io/part-of: sylva
