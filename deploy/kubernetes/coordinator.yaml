# One coordinator: it owns the SQLite database, so exactly one replica with a volume.
# The tokens live in one Secret, read by this StatefulSet and by worker.yaml:
#   kubectl create secret generic flywheel-tokens \
#     --from-literal=FLYWHEEL_ADMIN_TOKENS="$ADMIN" \
#     --from-literal=FLYWHEEL_WORKER_TOKENS="$WORKER" \
#     --from-literal=FLYWHEEL_WORKER_TOKEN="$WORKER"
# (FLYWHEEL_*_TOKENS: the tokens the coordinator accepts, comma separated, so that one
# can be rotated in beside the old; FLYWHEEL_WORKER_TOKEN: the one the workers present.)
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: flywheel-coordinator
spec:
  serviceName: flywheel-coordinator-headless
  replicas: 1
  selector:
    matchLabels: { app: flywheel-coordinator }
  template:
    metadata:
      labels: { app: flywheel-coordinator }
    spec:
      # SIGTERM drains: calls under way answered (10 s at most), queued writes committed.
      terminationGracePeriodSeconds: 30
      containers:
        - name: coordinator
          # Built from deploy/container/Containerfile and pushed to your registry.
          image: registry.example.com/flywheel:0.1.0
          args: ["coordinator", "--listen", "0.0.0.0:50051", "--db", "/data/flywheel.db"]
          env:
            - name: FLYWHEEL_ADMIN_TOKENS
              valueFrom:
                secretKeyRef: { name: flywheel-tokens, key: FLYWHEEL_ADMIN_TOKENS }
            - name: FLYWHEEL_WORKER_TOKENS
              valueFrom:
                secretKeyRef: { name: flywheel-tokens, key: FLYWHEEL_WORKER_TOKENS }
          ports:
            - { containerPort: 50051, name: grpc }
          resources:
            requests: { cpu: "1", memory: 1Gi }
          volumeMounts:
            - { name: data, mountPath: /data }
  volumeClaimTemplates:
    - metadata: { name: data }
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests: { storage: 20Gi }
---
# The StatefulSet's governing Service: headless, for the pod's stable DNS name.
apiVersion: v1
kind: Service
metadata:
  name: flywheel-coordinator-headless
spec:
  clusterIP: None
  selector: { app: flywheel-coordinator }
  ports:
    - { port: 50051, targetPort: grpc, name: grpc }
---
# What workers and clients connect to: http://flywheel-coordinator:50051
apiVersion: v1
kind: Service
metadata:
  name: flywheel-coordinator
spec:
  selector: { app: flywheel-coordinator }
  ports:
    - { port: 50051, targetPort: grpc, name: grpc }
