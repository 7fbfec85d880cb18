# The Ray cluster paampc's shards and trainings run on, managed by the KubeRay operator.
# Head: no CPUs for tasks (it keeps the GCS responsive); workers: one Ray CPU per requested core,
# every pod mounts the shared dataset volume at /data (the workers write the shards themselves).
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: paampc
spec:
  rayVersion: "2.61.0"  # the ray of the image (pyproject: ray[default]>=2.50,<3)
  headGroupSpec:
    rayStartParams:
      num-cpus: "0"
      dashboard-host: "0.0.0.0"
    template:
      spec:
        # the image's user (uid 10001); fsGroup makes the empty volume writable for it
        securityContext: {runAsUser: 10001, runAsGroup: 10001, runAsNonRoot: true, fsGroup: 10001}
        containers:
          - name: ray-head
            image: registry.example.com/paampc:0.1.0
            resources:
              requests: {cpu: "2", memory: 4Gi}
              limits: {cpu: "2", memory: 4Gi}
            ports:
              - {containerPort: 6379, name: gcs}
              - {containerPort: 8265, name: dashboard}
            volumeMounts:
              - {name: paampc-data, mountPath: /data}
        volumes:
          - name: paampc-data
            persistentVolumeClaim: {claimName: paampc-data}
  workerGroupSpecs:
    - groupName: solvers
      replicas: 4
      minReplicas: 1
      maxReplicas: 64
      rayStartParams: {}
      template:
        spec:
          securityContext: {runAsUser: 10001, runAsGroup: 10001, runAsNonRoot: true, fsGroup: 10001}
          containers:
            - name: ray-worker
              image: registry.example.com/paampc:0.1.0
              # IPOPT + MUMPS run one shard per core; memory per shard stays well under 1 GiB
              resources:
                requests: {cpu: "8", memory: 16Gi}
                limits: {cpu: "8", memory: 16Gi}
              volumeMounts:
                - {name: paampc-data, mountPath: /data}
          volumes:
            - name: paampc-data
              persistentVolumeClaim: {claimName: paampc-data}
