# PodDisruptionBudgets for the workers: a node drain or upgrade evicts at most a quarter of each
# worker Deployment at a time (at least one pod), and each evicted worker drains its tasks in its
# termination grace. KEDA's scale-downs are not evictions and are not limited by these.
# The coordinator has none on purpose: it is a single replica, so any budget that protects it
# would block every drain of its node. Evicting it costs a restart on the same volume (running
# jobs resume, workers and `sylva submit` reconnect); drain its node when that is acceptable.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: sylva-worker-gpu
  namespace: sylva
  labels:
    app.kubernetes.io/part-of: sylva
spec:
  maxUnavailable: 25%
  selector:
    matchLabels:
      app.kubernetes.io/name: sylva-worker-gpu
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: sylva-worker-cpu
  namespace: sylva
  labels:
    app.kubernetes.io/part-of: sylva
spec:
  maxUnavailable: 25%
  selector:
    matchLabels:
      app.kubernetes.io/name: sylva-worker-cpu
