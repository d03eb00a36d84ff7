# Two Services for the coordinator. sylva-coordinator: port 7400 `grpc`, what workers and clients
# dial (tokens and TLS); ClusterIP, reach it from outside with `kubectl port-forward` or make it a
# LoadBalancer. sylva-coordinator-ops: cluster-internal, the plaintext ops port 7401 without tokens
# (gRPC health and KEDA's external scaler, nothing else) and the Prometheus metrics port 9400;
# never expose it outside the cluster.
apiVersion: v1
kind: Service
metadata:
  name: sylva-coordinator
  namespace: sylva
  labels:
    app.kubernetes.io/name: sylva-coordinator
    app.kubernetes.io/part-of: sylva
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: sylva-coordinator
  ports:
    - {name: grpc, port: 7400, targetPort: grpc}
---
apiVersion: v1
kind: Service
metadata:
  name: sylva-coordinator-ops
  namespace: sylva
  labels:
    app.kubernetes.io/name: sylva-coordinator
    app.kubernetes.io/part-of: sylva
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: sylva-coordinator
  ports:
    - {name: ops, port: 7401, targetPort: ops}
    - {name: metrics, port: 9400, targetPort: metrics}
