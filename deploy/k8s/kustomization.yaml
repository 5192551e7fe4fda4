# kubectl apply -k deploy/k8s
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: geoattn
resources:
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
