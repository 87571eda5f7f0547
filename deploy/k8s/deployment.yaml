# The pose service: one onnxruntime process per pod, POSE_THREADS = the pod's CPU request/limit
# (whole CPUs, requests = limits, so the pod is Guaranteed and its threads never oversubscribe).
# Scale out with replicas (hpa.yaml), not with threads.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dclpose
  labels:
    app.kubernetes.io/name: dclpose
    app.kubernetes.io/component: pose-service
spec:
  replicas: 2
  revisionHistoryLimit: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: dclpose
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: dclpose
        app.kubernetes.io/component: pose-service
    spec:
      terminationGracePeriodSeconds: 30
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: pose
          # Push the image built from ./Dockerfile to your registry and name it here.
          image: dclpose-service:0.1.0
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8080
              protocol: TCP
          env:
            - name: POSE_THREADS
              value: "2"
            - name: POSE_MAX_BATCH
              value: "1"
            - name: POSE_LOG_FORMAT
              value: json
            # The /v1 routes (pose, onboarding) need an API key: the Secret must exist before the
            # pod starts (not optional), e.g.
            #   kubectl create secret generic dclpose-api-keys --from-literal=keys="$(openssl rand -hex 32)"
            - name: POSE_API_KEYS
              valueFrom:
                secretKeyRef:
                  name: dclpose-api-keys
                  key: keys
            # Rebuilt feature-cache entries go here: /models/demo (and a read-only model volume)
            # cannot be written, and an object whose entry is stale would otherwise be unavailable.
            - name: POSE_CACHE_DIR
              value: /var/cache/dclpose
            # Memory per pod (limit 1Gi, idle RSS ~150-260 MiB): each pose request may decode at most
            # POSE_MAX_DECODED_MB (checked from the image headers before decoding), and all requests
            # in flight together hold at most POSE_MEMORY_POOL_MB (docs/API.md, "Memory").
            - name: POSE_MAX_DECODED_MB
              value: "128"
            - name: POSE_MEMORY_POOL_MB
              value: "384"
            - name: POSE_MAX_CONCURRENT_ONBOARDING
              value: "1"
            - name: MALLOC_ARENA_MAX
              value: "2"
            # Another model: mount its export folder (e.g. a read-only PVC at /models/mymodel)
            # and set POSE_MODEL_DIR=/models/mymodel; the image's default is the demo model.
          # Measured peak RSS 212 MB (demo model, 640 x 480 frames, max batch 1); 416 MiB under four
          # concurrent 4096 x 3072 frames at the decoded limit (bench/memory_probe.py); the rest is
          # headroom for request bodies, batching and onboarding.
          resources:
            requests:
              cpu: "2"
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 1Gi
          startupProbe:
            httpGet:
              path: /livez
              port: http
            periodSeconds: 2
            failureThreshold: 30
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 3
          livenessProbe:
            httpGet:
              path: /livez
              port: http
            periodSeconds: 15
            timeoutSeconds: 3
            failureThreshold: 3
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
            - name: onboarded
              mountPath: /var/lib/dclpose/onboarded
            - name: cache
              mountPath: /var/cache/dclpose
      volumes:
        - name: tmp
          emptyDir: {}
        # Feature entries rebuilt by this pod (POSE_CACHE_DIR); a few hundred KiB per object.
        - name: cache
          emptyDir:
            sizeLimit: 256Mi
        # Onboarded objects (POST /v1/objects) live per pod here; use a ReadWriteMany PVC to
        # share them between replicas.
        - name: onboarded
          emptyDir: {}
