# GPU workers: a Deployment whose pods each get one NVIDIA GPU (nvidia.com/gpu: 1, from the NVIDIA
# device plugin or GPU Operator) and run `sylva worker --backend wgpu`, one worker loop per
# adapter the pod sees (here one). The image is the Dockerfile's `gpu` target, which carries the
# Vulkan loader and NVIDIA's ICD file but no software Vulkan driver. Workers dial out to the
# coordinator over TLS with a worker token; they serve only Prometheus metrics (port 9401,
# --metrics-listen). `replicas` is left to KEDA
# (keda-scaledobject.yaml); without KEDA: kubectl -n sylva scale deployment/sylva-worker-gpu
# --replicas=N.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: sylva-worker-gpu
  namespace: sylva
  labels:
    app.kubernetes.io/name: sylva-worker-gpu
    app.kubernetes.io/component: worker
    app.kubernetes.io/part-of: sylva
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: sylva-worker-gpu
  template:
    metadata:
      labels:
        app.kubernetes.io/name: sylva-worker-gpu
        app.kubernetes.io/component: worker
        app.kubernetes.io/part-of: sylva
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9401"
        prometheus.io/path: /metrics
    spec:
      # SIGTERM drains: the worker takes no new tasks and finishes those in flight (tiles take
      # seconds, a species lighting solve can take minutes). A worker still busy when the grace
      # ends is killed; its tasks go to other workers once its lease times out.
      terminationGracePeriodSeconds: 300
      # Where the GPU Operator's runtime is not the node's default:
      # runtimeClassName: nvidia
      tolerations:
        - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
      containers:
        - name: worker
          image: sylva-gpu:latest
          args:
            - worker
            - --coordinator
            - https://sylva-coordinator.sylva.svc:7400
            - --ca
            - /tls/ca.crt
            - --backend
            - wgpu
            - --cache-dir
            - /cache
            - --metrics-listen
            - 0.0.0.0:9401
          env:
            - name: SYLVA_TOKEN
              valueFrom:
                secretKeyRef: {name: sylva-tokens, key: worker}
            # `graphics` makes the NVIDIA container runtime mount the driver's Vulkan library
            # (libGLX_nvidia.so.0); the image sets it too.
            - name: NVIDIA_DRIVER_CAPABILITIES
              value: graphics,compute,utility
          ports:
            - {name: metrics, containerPort: 9401}
          resources:
            requests: {cpu: "4", memory: 8Gi, nvidia.com/gpu: 1}
            limits: {nvidia.com/gpu: 1}
          securityContext:
            allowPrivilegeEscalation: false
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: blob-cache, mountPath: /cache}
            - {name: ca, mountPath: /tls, readOnly: true}
      volumes:
        # Blobs and solved lighting, fetched again after a reschedule (--cache-max-bytes: 4 GiB).
        - name: blob-cache
          emptyDir: {sizeLimit: 8Gi}
        # ca.crt: the CA that signed the coordinator's certificate.
        - name: ca
          secret: {secretName: sylva-ca}
