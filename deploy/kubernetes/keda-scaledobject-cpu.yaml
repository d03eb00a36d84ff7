# KEDA autoscaling of the CPU workers, as keda-scaledobject.yaml does for the GPU workers. The
# scaler counts every outstanding task whatever backend will run it, so with both Deployments in
# place each one is sized as if it alone served the queue (each up to its maxReplicaCount).
# tasksPerWorker 2 is what one CPU worker keeps in flight (its default --credits).
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata:
  name: sylva-worker-cpu
  namespace: sylva
  labels:
    app.kubernetes.io/part-of: sylva
spec:
  scaleTargetRef:
    name: sylva-worker-cpu
  minReplicaCount: 0
  maxReplicaCount: 8
  pollingInterval: 10
  cooldownPeriod: 300
  triggers:
    - type: external
      metadata:
        scalerAddress: sylva-coordinator-ops.sylva.svc.cluster.local:7401
        tasksPerWorker: "2"
