# pi2-dist on Kubernetes: a router (Deployment + Service), workers (Deployment, scale with
# `kubectl -n pi2 scale deploy/pi2-worker --replicas=N`) and one learner run (Job) writing to a PVC.
# Plain TCP inside the cluster network; see deploy/README.md for TLS.
# Image: build deploy/Dockerfile and push it where the cluster pulls from; edit `image:` below.
apiVersion: v1
kind: Namespace
metadata:
  name: pi2
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: pi2-router
  namespace: pi2
  labels: {app.kubernetes.io/name: pi2, app.kubernetes.io/component: router}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: pi2, app.kubernetes.io/component: router}
  template:
    metadata:
      labels: {app.kubernetes.io/name: pi2, app.kubernetes.io/component: router}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 10001}
      containers:
        - name: router
          image: pi2-dist:0.1.0
          args: ["router", "--listen", "tcp/0.0.0.0:7447"]
          ports:
            - {name: zenoh, containerPort: 7447, protocol: TCP}
          readinessProbe:
            tcpSocket: {port: zenoh}
            periodSeconds: 5
          resources:
            requests: {cpu: 250m, memory: 128Mi}
            limits: {memory: 512Mi}
---
apiVersion: v1
kind: Service
metadata:
  name: pi2-router
  namespace: pi2
spec:
  selector: {app.kubernetes.io/name: pi2, app.kubernetes.io/component: router}
  ports:
    - {name: zenoh, port: 7447, targetPort: zenoh, protocol: TCP}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: pi2-worker
  namespace: pi2
  labels: {app.kubernetes.io/name: pi2, app.kubernetes.io/component: worker}
spec:
  replicas: 4
  selector:
    matchLabels: {app.kubernetes.io/name: pi2, app.kubernetes.io/component: worker}
  template:
    metadata:
      labels: {app.kubernetes.io/name: pi2, app.kubernetes.io/component: worker}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 10001}
      containers:
        - name: worker
          image: pi2-dist:0.1.0
          env:
            - name: POD_NAME
              valueFrom: {fieldRef: {fieldPath: metadata.name}}
          args: ["worker", "--connect", "tcp/pi2-router.pi2.svc:7447", "--id", "$(POD_NAME)", "--threads", "1"]
          resources:
            requests: {cpu: "1", memory: 256Mi}
            limits: {cpu: "1", memory: 1Gi}
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: pi2-runs
  namespace: pi2
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests: {storage: 1Gi}
---
apiVersion: batch/v1
kind: Job
metadata:
  name: pi2-learner-viapoint-10
  namespace: pi2
spec:
  backoffLimit: 3
  template:
    metadata:
      labels: {app.kubernetes.io/name: pi2, app.kubernetes.io/component: learner}
    spec:
      restartPolicy: OnFailure
      securityContext: {runAsNonRoot: true, runAsUser: 10001, fsGroup: 10001}
      containers:
        - name: learner
          image: pi2-dist:0.1.0
          # a retried pod resumes the run from its checkpoint instead of starting over
          command: ["/bin/sh", "-c"]
          args:
            - >-
              d=/runs/viapoint-10-s0;
              if [ -f "$d/checkpoint.npz" ]; then exec pi2 learner --resume "$d" --no-progress;
              else exec pi2 learner --connect tcp/pi2-router.pi2.svc:7447 --task viapoint-10
              --updates 100 --rollouts 10 --seed 0 --run-id viapoint-10-s0 --out "$d" --no-progress; fi
          volumeMounts:
            - {name: runs, mountPath: /runs}
          resources:
            requests: {cpu: 500m, memory: 256Mi}
      volumes:
        - name: runs
          persistentVolumeClaim: {claimName: pi2-runs}
