# The coordinator: a StatefulSet of exactly one replica. Its data folder (--data-dir /data) holds
# the SQLite state, the blob store, the jobs' scratch frames and outputs; it lives on the
# PersistentVolumeClaim made from the volumeClaimTemplate, so a restarted or rescheduled pod
# resumes its running jobs. One coordinator per folder: never scale this above 1 (a second one
# would refuse the folder anyway, and the volume is ReadWriteOnce).
# Ports: 7400 `grpc` (clients and workers; tokens and TLS), 7401 `ops` (plaintext, no tokens:
# gRPC health and KEDA's external scaler only; the probes and KEDA use it), 9400 `metrics`
# (Prometheus text on GET /metrics); docs/operations.md describes both.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: sylva-coordinator
  namespace: sylva
  labels:
    app.kubernetes.io/name: sylva-coordinator
    app.kubernetes.io/part-of: sylva
spec:
  replicas: 1
  serviceName: sylva-coordinator
  selector:
    matchLabels:
      app.kubernetes.io/name: sylva-coordinator
  template:
    metadata:
      labels:
        app.kubernetes.io/name: sylva-coordinator
        app.kubernetes.io/part-of: sylva
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9400"
        prometheus.io/path: /metrics
    spec:
      # SIGTERM closes the worker streams and stops serving; committed state is on the volume.
      terminationGracePeriodSeconds: 60
      securityContext:
        # The image's sylva user; fsGroup makes the volume writable for it.
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        fsGroupChangePolicy: OnRootMismatch
      containers:
        - name: coordinator
          image: sylva:latest
          args:
            - coordinator
            - --listen
            - 0.0.0.0:7400
            - --ops-listen
            - 0.0.0.0:7401
            - --metrics-listen
            - 0.0.0.0:9400
            - --data-dir
            - /data
            - --tls-cert
            - /tls/tls.crt
            - --tls-key
            - /tls/tls.key
          env:
            # role:name:token, comma-separated (docs/deploy.md shows how to make the Secret).
            - name: SYLVA_COORDINATOR_TOKENS
              valueFrom:
                secretKeyRef: {name: sylva-tokens, key: coordinator}
          ports:
            - {name: grpc, containerPort: 7400}
            - {name: ops, containerPort: 7401}
            - {name: metrics, containerPort: 9400}
          # Kubelet's gRPC probes can do neither TLS nor tokens, so they ask the plaintext ops
          # port's grpc.health.v1.Health, which says SERVING once the state store is open. A
          # restart takes back the previous state before it serves: the startup probe allows
          # 10 minutes for that.
          startupProbe:
            grpc: {port: 7401}
            periodSeconds: 5
            failureThreshold: 120
          readinessProbe:
            grpc: {port: 7401}
            periodSeconds: 10
          livenessProbe:
            grpc: {port: 7401}
            periodSeconds: 20
            timeoutSeconds: 5
            failureThreshold: 6
          resources:
            requests: {cpu: "1", memory: 2Gi}
          securityContext:
            allowPrivilegeEscalation: false
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: data, mountPath: /data}
            - {name: tls, mountPath: /tls, readOnly: true}
      volumes:
        # A kubernetes.io/tls Secret: tls.crt (chain) and tls.key.
        - name: tls
          secret: {secretName: sylva-tls}
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: [ReadWriteOnce]
        # Room for max_blob_store_bytes plus max_frame_disk_bytes (8 + 64 GiB by default) and
        # the database. The cluster's default StorageClass unless storageClassName is set.
        resources:
          requests: {storage: 80Gi}
