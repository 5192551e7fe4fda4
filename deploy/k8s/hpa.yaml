# Scale on CPU: inference is CPU-bound and every replica is stateless, so CPU utilisation tracks load.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: geoattn
  labels:
    app.kubernetes.io/name: geoattn
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: geoattn
  minReplicas: 2
  maxReplicas: 10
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
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Percent
          value: 50
          periodSeconds: 60
