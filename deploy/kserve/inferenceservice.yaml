# geoattn on KServe, Open Inference Protocol (v2): a ServingRuntime that runs the geoattn image, and an
# InferenceService that uses it with `protocolVersion: v2`. The models are baked into the image
# (docker/Dockerfile), so no storageUri. Clients: any KServe v2 / Triton client, e.g.
#   POST /v2/models/ga/infer   (input `points` FP32 [M,3]; outputs `normals`, `sharp_probability`, `sharp`)
# Serverless mode (Knative) routes one port per container: HTTP/1 on 8080 here. For gRPC (port 50051,
# inference.GRPCInferenceService) use the RawDeployment variant in inferenceservice-raw.yaml.
apiVersion: serving.kserve.io/v1alpha1
kind: ServingRuntime
metadata:
  name: geoattn
  labels:
    app.kubernetes.io/name: geoattn
spec:
  supportedModelFormats:
    - name: geoattn
      version: "1"
      autoSelect: true
  protocolVersions:
    - v2
    - grpc-v2
  containers:
    - name: kserve-container
      image: geoattn:0.1.0-cpu
      args: ["serve", "--models-dir", "/opt/geoattn/models"]
      env:
        - name: GEOATTN_HTTP_ADDR
          value: "0.0.0.0:8080"
        - name: GEOATTN_GRPC_ADDR
          value: "0.0.0.0:50051"
        - name: GEOATTN_THREADS   # one intra-op thread per session...
          value: "1"
        - name: GEOATTN_SESSIONS  # ...and a session per CPU of limits.cpu: one patch per core at once
          value: "2"
        - name: GEOATTN_API_KEY   # Authorization: Bearer <key> on every route but the probes and /metrics
          valueFrom:
            secretKeyRef:
              name: geoattn-api-key
              key: api-key
      ports:
        - name: http1
          containerPort: 8080
          protocol: TCP
      resources:
        requests:
          cpu: "2"
          memory: 2Gi
        limits:
          cpu: "2"
          memory: 4Gi
      readinessProbe:
        httpGet:
          path: /ready
          port: 8080
        periodSeconds: 5
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        allowPrivilegeEscalation: false
        capabilities:
          drop: ["ALL"]
---
apiVersion: serving.kserve.io/v1beta1
kind: InferenceService
metadata:
  name: geoattn
  labels:
    app.kubernetes.io/name: geoattn
spec:
  predictor:
    minReplicas: 1
    maxReplicas: 8
    scaleMetric: cpu
    scaleTarget: 70
    timeout: 120
    model:
      modelFormat:
        name: geoattn
        version: "1"
      runtime: geoattn
      protocolVersion: v2
      resources:
        requests:
          cpu: "2"
          memory: 2Gi
        limits:
          cpu: "2"
          memory: 4Gi
