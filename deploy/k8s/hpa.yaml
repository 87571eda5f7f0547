# Adds pods when their CPU use (against the 2-CPU request) stays above 70 %; needs metrics-server.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: dclpose
  labels:
    app.kubernetes.io/name: dclpose
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: dclpose
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 30
    scaleDown:
      stabilizationWindowSeconds: 300
