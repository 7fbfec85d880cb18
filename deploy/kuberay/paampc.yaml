# paampc's own services next to the RayCluster of raycluster.yaml (same namespace):
# the shared dataset volume, the API (REST, dashboard, tuning, synthesis scheduler) and the
# training service. Both read the database URL from the Secret paampc-db (key url), which you
# create yourself; nothing here holds a credential.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: paampc-data
spec:
  accessModes: [ReadWriteMany]  # every Ray worker writes shards: needs RWX (NFS, CephFS, EFS, Filestore)
  resources:
    requests: {storage: 500Gi}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: paampc-api
spec:
  replicas: 1  # one scheduler and one tuning engine per database
  strategy: {type: Recreate}
  selector:
    matchLabels: {app: paampc-api}
  template:
    metadata:
      labels: {app: paampc-api}
    spec:
      # the image's user (uid 10001); fsGroup makes the empty volume writable for it
      securityContext: {runAsUser: 10001, runAsGroup: 10001, runAsNonRoot: true, fsGroup: 10001}
      containers:
        - name: api
          image: registry.example.com/paampc:0.1.0
          command: ["paampc", "serve", "--host", "0.0.0.0", "--port", "8000", "--auth", "--no-training",
                    "--data-dir", "/data", "--store", "/data/datasets",
                    "--ray-address", "paampc-head-svc:6379"]
          env:
            - name: PAAMPC_DATABASE_URL  # read from the environment: never on a command line
              valueFrom:
                secretKeyRef: {name: paampc-db, key: url}
          ports:
            - {containerPort: 8000, name: http}
          readinessProbe:
            httpGet: {path: /api/v1/health/ready, port: http}
            periodSeconds: 5
          livenessProbe:
            httpGet: {path: /api/v1/health/live, port: http}
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests: {cpu: "2", memory: 4Gi}
          volumeMounts:
            - {name: paampc-data, mountPath: /data}
      volumes:
        - name: paampc-data
          persistentVolumeClaim: {claimName: paampc-data}
---
apiVersion: v1
kind: Service
metadata:
  name: paampc-api
spec:
  selector: {app: paampc-api}
  ports:
    - {name: http, port: 80, targetPort: http}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: paampc-training
spec:
  replicas: 1  # trainings run one at a time, each as a Ray task somewhere in the cluster
  strategy: {type: Recreate}
  selector:
    matchLabels: {app: paampc-training}
  template:
    metadata:
      labels: {app: paampc-training}
    spec:
      securityContext: {runAsUser: 10001, runAsGroup: 10001, runAsNonRoot: true, fsGroup: 10001}
      containers:
        - name: training
          image: registry.example.com/paampc:0.1.0
          command: ["paampc", "training-service", "--data-dir", "/data",
                    "--ray-address", "paampc-head-svc:6379"]
          env:
            - name: PAAMPC_DATABASE_URL
              valueFrom:
                secretKeyRef: {name: paampc-db, key: url}
          resources:
            requests: {cpu: "1", memory: 2Gi}
          volumeMounts:
            - {name: paampc-data, mountPath: /data}
      volumes:
        - name: paampc-data
          persistentVolumeClaim: {claimName: paampc-data}
