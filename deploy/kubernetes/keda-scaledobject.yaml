# KEDA autoscaling of the GPU workers, from 0 to maxReplicaCount. The coordinator serves KEDA's
# external scaler protocol (externalscaler.ExternalScaler) on its plaintext ops port. It reports
# sylva_outstanding_tasks: every unfinished tile and lighting task of running jobs (waiting for
# lighting, queued or running). It is active while any task is outstanding, so KEDA starts a worker within a
# pollingInterval of a submission and scales to zero cooldownPeriod seconds after the last task.
# In between, the HPA that KEDA makes keeps about outstanding / tasksPerWorker replicas: 32 is
# what one GPU worker keeps in flight (its default --credits). Needs KEDA (docs/deploy.md).
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata:
  name: sylva-worker-gpu
  namespace: sylva
  labels:
    app.kubernetes.io/part-of: sylva
spec:
  scaleTargetRef:
    name: sylva-worker-gpu
  minReplicaCount: 0
  maxReplicaCount: 8
  pollingInterval: 10
  cooldownPeriod: 300
  triggers:
    - type: external
      metadata:
        scalerAddress: sylva-coordinator-ops.sylva.svc.cluster.local:7401
        tasksPerWorker: "32"
