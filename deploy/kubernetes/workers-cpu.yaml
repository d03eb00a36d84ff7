# CPU workers: the GPU workers' Deployment without a GPU, `sylva worker --backend cpu` on the
# pod's cores (the CPU/lavapipe image, the Dockerfile's default target). For clusters without
# GPUs, or beside the GPU workers. `replicas` is left to KEDA (keda-scaledobject-cpu.yaml);
# without KEDA: kubectl -n sylva scale deployment/sylva-worker-cpu --replicas=N.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: sylva-worker-cpu
  namespace: sylva
  labels:
    app.kubernetes.io/name: sylva-worker-cpu
    app.kubernetes.io/component: worker
    app.kubernetes.io/part-of: sylva
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: sylva-worker-cpu
  template:
    metadata:
      labels:
        app.kubernetes.io/name: sylva-worker-cpu
        app.kubernetes.io/component: worker
        app.kubernetes.io/part-of: sylva
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9401"
        prometheus.io/path: /metrics
    spec:
      # SIGTERM drains (see workers-gpu.yaml); a lighting solve on CPU cores takes longer.
      terminationGracePeriodSeconds: 600
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
      containers:
        - name: worker
          image: sylva:latest
          args:
            - worker
            - --coordinator
            - https://sylva-coordinator.sylva.svc:7400
            - --ca
            - /tls/ca.crt
            - --backend
            - cpu
            - --cache-dir
            - /cache
            - --metrics-listen
            - 0.0.0.0:9401
          env:
            - name: SYLVA_TOKEN
              valueFrom:
                secretKeyRef: {name: sylva-tokens, key: worker}
          ports:
            - {name: metrics, containerPort: 9401}
          # Requests equal to limits: the render threads get the cores they are sized for.
          resources:
            requests: {cpu: "4", memory: 8Gi}
            limits: {cpu: "4", memory: 8Gi}
          securityContext:
            allowPrivilegeEscalation: false
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: blob-cache, mountPath: /cache}
            - {name: ca, mountPath: /tls, readOnly: true}
      volumes:
        - name: blob-cache
          emptyDir: {sizeLimit: 8Gi}
        - name: ca
          secret: {secretName: sylva-ca}
