# Workers are stateless: scale freely. SIGTERM on scale-down finishes the episodes
# under way and gives back the rest, within the grace period.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: flywheel-worker
spec:
  replicas: 4
  selector:
    matchLabels: { app: flywheel-worker }
  template:
    metadata:
      labels: { app: flywheel-worker }
    spec:
      terminationGracePeriodSeconds: 120
      containers:
        - name: worker
          # Built from deploy/container/Containerfile and pushed to your registry.
          image: registry.example.com/flywheel:0.1.0
          args: ["--data-dir", "/cache", "worker", "--slots", "8"]
          env:
            - { name: FLYWHEEL_COORDINATOR, value: "http://flywheel-coordinator:50051" }
            - name: FLYWHEEL_TOKEN
              valueFrom:
                secretKeyRef: { name: flywheel-tokens, key: FLYWHEEL_WORKER_TOKEN }
          resources:
            requests: { cpu: "8", memory: 4Gi }
            limits: { cpu: "8", memory: 8Gi }
          volumeMounts:
            - { name: cache, mountPath: /cache }
      volumes:
        - name: cache
          emptyDir: {}
