# geoattn on KServe as a custom container, RawDeployment mode (a plain Deployment + Service + HPA, no
# Knative), which allows both ports: the Open Inference Protocol over HTTP (8080, /v2/...) and over gRPC
# (50051, inference.GRPCInferenceService). The v2 protocol is what the container speaks on both.
apiVersion: serving.kserve.io/v1beta1
kind: InferenceService
metadata:
  name: geoattn-raw
  labels:
    app.kubernetes.io/name: geoattn
  annotations:
    serving.kserve.io/deploymentMode: RawDeployment
    serving.kserve.io/autoscalerClass: hpa
    serving.kserve.io/metric: cpu
    serving.kserve.io/targetUtilizationPercentage: "70"
spec:
  predictor:
    minReplicas: 2
    maxReplicas: 10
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
          - name: PROTOCOL
            value: v2
        ports:
          - name: http1
            containerPort: 8080
            protocol: TCP
          - name: h2c
            containerPort: 50051
            protocol: TCP
        resources:
          requests:
            cpu: "2"
            memory: 2Gi
          limits:
            cpu: "2"
            memory: 4Gi
        livenessProbe:
          httpGet:
            path: /health
            port: 8080
          periodSeconds: 10
        readinessProbe:
          httpGet:
            path: /ready
            port: 8080
          periodSeconds: 5
        securityContext:
          runAsNonRoot: true
          runAsUser: 10001
          allowPrivilegeEscalation: false
          readOnlyRootFilesystem: true
          capabilities:
            drop: ["ALL"]
