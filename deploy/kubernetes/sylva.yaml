# sylva on Kubernetes: one coordinator (Deployment + Service) and a scalable worker Deployment.
#   kubectl create namespace sylva
#   kubectl -n sylva create secret generic sylva-tokens \
#     --from-literal=coordinator="submit:me:$(openssl rand -hex 16),worker:nodes:$WORKER_TOKEN" \
#     --from-literal=worker="$WORKER_TOKEN"
#   kubectl apply -f deploy/kubernetes/sylva.yaml
#   kubectl -n sylva port-forward svc/sylva-coordinator 7400:7400
#   sylva submit scene.toml --coordinator http://127.0.0.1:7400 -o out.exr
apiVersion: v1
kind: Namespace
metadata:
  name: sylva
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: sylva-coordinator
  namespace: sylva
spec:
  # One coordinator: job state lives in its memory; blobs, scratch frames and outputs on its
  # data volume (room for the blob store's and the frames' caps: 8 + 64 GiB by default).
  replicas: 1
  selector:
    matchLabels: {app: sylva-coordinator}
  template:
    metadata:
      labels: {app: sylva-coordinator}
    spec:
      containers:
        - name: coordinator
          image: sylva:latest
          args: ["coordinator", "--listen", "0.0.0.0:7400", "--data-dir", "/data"]
          env:
            - name: SYLVA_COORDINATOR_TOKENS
              valueFrom: {secretKeyRef: {name: sylva-tokens, key: coordinator}}
          ports:
            - {name: grpc, containerPort: 7400}
          readinessProbe:
            tcpSocket: {port: grpc}
          volumeMounts:
            - {name: data, mountPath: /data}
          resources:
            requests: {cpu: "1", memory: 2Gi}
      volumes:
        - name: data
          emptyDir: {sizeLimit: 80Gi}
---
apiVersion: v1
kind: Service
metadata:
  name: sylva-coordinator
  namespace: sylva
spec:
  selector: {app: sylva-coordinator}
  ports:
    - {name: grpc, port: 7400, targetPort: grpc}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: sylva-worker
  namespace: sylva
spec:
  replicas: 4
  selector:
    matchLabels: {app: sylva-worker}
  template:
    metadata:
      labels: {app: sylva-worker}
    spec:
      # SIGTERM drains the worker; give in-flight tiles time to finish.
      terminationGracePeriodSeconds: 60
      containers:
        - name: worker
          image: sylva:latest
          args: ["worker", "--coordinator", "http://sylva-coordinator.sylva.svc:7400",
                 "--backend", "auto", "--cache-dir", "/cache"]
          env:
            - name: SYLVA_TOKEN
              valueFrom: {secretKeyRef: {name: sylva-tokens, key: worker}}
          volumeMounts:
            - {name: blob-cache, mountPath: /cache}
          resources:
            requests: {cpu: "4", memory: 8Gi}
      volumes:
        - name: blob-cache
          emptyDir: {sizeLimit: 8Gi}
