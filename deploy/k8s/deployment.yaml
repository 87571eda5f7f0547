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
            # Another model: mount its export folder (e.g. a read-only PVC at /models/mymodel)
            # and set POSE_MODEL_DIR=/models/mymodel; the image's default is the demo model.
          # Measured peak RSS 212 MB (demo model, 640 x 480 frames, max batch 1); the headroom is for
          # large frames, batching and onboarding.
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
      volumes:
        - name: tmp
          emptyDir: {}
        # Onboarded objects (POST /v1/objects) live per pod here; use a ReadWriteMany PVC to
        # share them between replicas.
        - name: onboarded
          emptyDir: {}
