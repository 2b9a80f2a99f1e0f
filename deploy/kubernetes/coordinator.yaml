# One coordinator: it owns the SQLite database, so exactly one replica with a volume.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: flywheel-coordinator
spec:
  serviceName: flywheel-coordinator
  replicas: 1
  selector:
    matchLabels: { app: flywheel-coordinator }
  template:
    metadata:
      labels: { app: flywheel-coordinator }
    spec:
      containers:
        - name: coordinator
          image: registry.example.com/flywheel:latest
          args: ["coordinator", "--listen", "0.0.0.0:50051", "--db", "/data/flywheel.db"]
          envFrom:
            - secretRef: { name: flywheel-tokens }   # FLYWHEEL_ADMIN_TOKENS, FLYWHEEL_WORKER_TOKENS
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
apiVersion: v1
kind: Service
metadata:
  name: flywheel-coordinator
spec:
  selector: { app: flywheel-coordinator }
  ports:
    - { port: 50051, targetPort: grpc, name: grpc }
