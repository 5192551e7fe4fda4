apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: geoattn
  labels:
    app.kubernetes.io/name: geoattn
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: geoattn
