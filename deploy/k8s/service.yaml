apiVersion: v1
kind: Service
metadata:
  name: geoattn
  labels:
    app.kubernetes.io/name: geoattn
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: geoattn
  ports:
    - name: http
      port: 8080
      targetPort: http
      protocol: TCP
      appProtocol: http
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      # Cleartext HTTP/2, so meshes and gateways balance gRPC per request rather than per connection.
      appProtocol: kubernetes.io/h2c
