# pi2-dist on Kubernetes over TLS + user/password + ACL, one identity per worker (instead of
# pi2.yaml, whose objects have the same names). Each pod mounts only its own role's Secret, made
# from one directory of deploy/make-certs.sh (ca.key stays on the admin machine):
#   deploy/make-certs.sh deploy/secrets --workers w1,w2 DNS:pi2-router.pi2.svc
#   kubectl create namespace pi2
#   kubectl -n pi2 create secret generic pi2-router --from-file=deploy/secrets/router
#   kubectl -n pi2 create secret generic pi2-learner --from-file=deploy/secrets/learner
#   kubectl -n pi2 create secret generic pi2-worker-w1 --from-file=deploy/secrets/workers/w1
#   kubectl -n pi2 create secret generic pi2-worker-w2 --from-file=deploy/secrets/workers/w2
#   kubectl apply -f deploy/k8s/pi2-secure.yaml
# A worker's identity is its id, so each worker id is its own Deployment of one replica (two pods
# with one id would collide; the second refuses to start). Another worker: make-certs.sh --workers
# w3, its Secret, a copy of the pi2-worker-w2 Deployment with w2 replaced by w3, then replace the
# pi2-router Secret (kubectl create secret ... --dry-run=client -o yaml | kubectl replace -f -) and
# `kubectl -n pi2 rollout restart deploy/pi2-router`. Worker ids on Kubernetes must be lowercase
# (they name Secrets and Deployments).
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
      securityContext: {runAsNonRoot: true, runAsUser: 10001, fsGroup: 10001}
      containers:
        - name: router
          image: pi2-dist:0.1.0
          args: ["router", "--config", "/etc/pi2/router/router.json5", "--listen", "tls/0.0.0.0:7447"]
          ports:
            - {name: zenoh, containerPort: 7447, protocol: TCP}
          readinessProbe:
            tcpSocket: {port: zenoh}
            periodSeconds: 5
          volumeMounts:
            - {name: identity, mountPath: /etc/pi2/router, readOnly: true}
          resources:
            requests: {cpu: 250m, memory: 128Mi}
            limits: {memory: 512Mi}
      volumes:
        - name: identity
          secret: {secretName: pi2-router, defaultMode: 0440}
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
  name: pi2-worker-w1
  namespace: pi2
  labels: {app.kubernetes.io/name: pi2, app.kubernetes.io/component: worker, pi2/worker: w1}
spec:
  replicas: 1
  strategy: {type: Recreate}    # never two pods with one worker id
  selector:
    matchLabels: {app.kubernetes.io/name: pi2, app.kubernetes.io/component: worker, pi2/worker: w1}
  template:
    metadata:
      labels: {app.kubernetes.io/name: pi2, app.kubernetes.io/component: worker, pi2/worker: w1}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 10001, fsGroup: 10001}
      containers:
        - name: worker
          image: pi2-dist:0.1.0
          args: ["worker", "--config", "/etc/pi2/workers/w1/worker.json5", "--connect",
                 "tls/pi2-router.pi2.svc:7447", "--id", "w1", "--threads", "1"]
          volumeMounts:
            - {name: identity, mountPath: /etc/pi2/workers/w1, readOnly: true}
          resources:
            requests: {cpu: "1", memory: 256Mi}
            limits: {cpu: "1", memory: 1Gi}
      volumes:
        - name: identity
          secret: {secretName: pi2-worker-w1, defaultMode: 0440}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: pi2-worker-w2
  namespace: pi2
  labels: {app.kubernetes.io/name: pi2, app.kubernetes.io/component: worker, pi2/worker: w2}
spec:
  replicas: 1
  strategy: {type: Recreate}    # never two pods with one worker id
  selector:
    matchLabels: {app.kubernetes.io/name: pi2, app.kubernetes.io/component: worker, pi2/worker: w2}
  template:
    metadata:
      labels: {app.kubernetes.io/name: pi2, app.kubernetes.io/component: worker, pi2/worker: w2}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 10001, fsGroup: 10001}
      containers:
        - name: worker
          image: pi2-dist:0.1.0
          args: ["worker", "--config", "/etc/pi2/workers/w2/worker.json5", "--connect",
                 "tls/pi2-router.pi2.svc:7447", "--id", "w2", "--threads", "1"]
          volumeMounts:
            - {name: identity, mountPath: /etc/pi2/workers/w2, readOnly: true}
          resources:
            requests: {cpu: "1", memory: 256Mi}
            limits: {cpu: "1", memory: 1Gi}
      volumes:
        - name: identity
          secret: {secretName: pi2-worker-w2, defaultMode: 0440}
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
              else exec pi2 learner --config /etc/pi2/learner/learner.json5
              --connect tls/pi2-router.pi2.svc:7447 --task viapoint-10
              --updates 100 --rollouts 10 --seed 0 --run-id viapoint-10-s0 --out "$d" --no-progress; fi
          volumeMounts:
            - {name: runs, mountPath: /runs}
            - {name: identity, mountPath: /etc/pi2/learner, readOnly: true}
          resources:
            requests: {cpu: 500m, memory: 256Mi}
      volumes:
        - name: runs
          persistentVolumeClaim: {claimName: pi2-runs}
        - name: identity
          secret: {secretName: pi2-learner, defaultMode: 0440}
