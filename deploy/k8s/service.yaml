apiVersion: v1
kind: Service
metadata:
  name: dclpose
  labels:
    app.kubernetes.io/name: dclpose
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: dclpose
  ports:
    - name: http
      port: 80
      targetPort: http
      protocol: TCP
