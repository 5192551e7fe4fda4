# geoattn on Kubernetes: stateless replicas behind one Service, scaled on CPU by the HPA.
# Image: docker/Dockerfile (CPU). Apply all of deploy/k8s with `kubectl apply -k deploy/k8s`.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: geoattn
  labels:
    app.kubernetes.io/name: geoattn
    app.kubernetes.io/component: inference
spec:
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: geoattn
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: geoattn
        app.kubernetes.io/component: inference
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      automountServiceAccountToken: false
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: geoattn
      containers:
        - name: geoattn
          image: geoattn:0.1.0-cpu
          imagePullPolicy: IfNotPresent
          args: ["serve", "--models-dir", "/opt/geoattn/models"]
          ports:
            - name: http
              containerPort: 8080
              protocol: TCP
            - name: grpc
              containerPort: 50051
              protocol: TCP
          env:
            - name: GEOATTN_HTTP_ADDR
              value: "0.0.0.0:8080"
            - name: GEOATTN_GRPC_ADDR
              value: "0.0.0.0:50051"
            # One intra-op thread per ONNX Runtime session and one session per CPU of limits.cpu: each core
            # runs its own patch (one session of 2 threads measured 6.04 s against 4.92 s on a 100k cloud, README).
            - name: GEOATTN_THREADS
              value: "1"
            - name: GEOATTN_SESSIONS
              value: "2"
            # CPU batching: one patch per run, no waiting (a batch of 4 measured 6.17 s against 4.92 s).
            - name: GEOATTN_MAX_BATCH
              value: "1"
            - name: GEOATTN_MAX_QUEUE_DELAY_MS
              value: "0"
            - name: RUST_LOG
              value: info
            # Every route but the probes and /metrics needs `Authorization: Bearer <key>`; the key comes from
            # the Secret geoattn-api-key (not in this directory: create it, see deploy/README.md), mounted as a
            # file so that it is not in the environment of the process.
            - name: GEOATTN_API_KEY_FILE
              value: /var/run/secrets/geoattn/api-key
          resources:
            # 2 cores per replica: the shape every figure in bench/results was measured on. Memory measured
            # there: 167 MiB peak for a 1M-point pca request, 650 MiB for a 1M-point ga request: the limit
            # leaves room for several large requests at once.
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              cpu: "2"
              memory: 4Gi
          startupProbe:
            httpGet:
              path: /health
              port: http
            periodSeconds: 2
            failureThreshold: 30
          livenessProbe:
            httpGet:
              path: /health
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          readinessProbe:
            httpGet:
              path: /ready
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          lifecycle:
            # Let the endpoints controller take the pod out of the Service before the server stops.
            preStop:
              sleep:
                seconds: 5
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
            - name: api-key
              mountPath: /var/run/secrets/geoattn
              readOnly: true
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
        - name: api-key
          secret:
            secretName: geoattn-api-key
            items:
              - key: api-key
                path: api-key
            defaultMode: 0440
