# geoattn over a scan archive: a Kubernetes Indexed Job of `geoattn batch`, one pod per index. Each pod predicts
# its share of the list (the files at positions p with p % completions == its JOB_COMPLETION_INDEX) from the shared
# volume into it, with the memory limit it runs under matched to the pod's memory request; a cloud that does not fit
# is read chunk by chunk (docs/out-of-core.md). A retried index skips the answers it already wrote.
#
#   kubectl apply -f deploy/batch/predict-job.yaml    # after writing /scans/list.txt on the volume
# Image: docker/Dockerfile (CPU). The volume: a ReadWriteMany claim `geoattn-scans` holding the scans and the list.
apiVersion: batch/v1
kind: Job
metadata:
  name: geoattn-batch
  labels:
    app.kubernetes.io/name: geoattn
    app.kubernetes.io/component: batch
spec:
  completionMode: Indexed
  # Workers the list is shared among; GEOATTN_BATCH_COUNT below must say the same.
  completions: 8
  parallelism: 4
  # A failed index is retried on its own, twice; the Job fails only when more than two indexes do.
  backoffLimitPerIndex: 2
  maxFailedIndexes: 2
  ttlSecondsAfterFinished: 86400
  template:
    metadata:
      labels:
        app.kubernetes.io/name: geoattn
        app.kubernetes.io/component: batch
    spec:
      restartPolicy: Never
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: geoattn
          image: geoattn:0.1.0-cpu
          imagePullPolicy: IfNotPresent
          args:
            - batch
            - /scans/list.txt
            - --output-dir
            - /scans/geoattn
            - --models-dir
            - /opt/geoattn/models
            - --model
            - pca
            - --orient
            - consistent
          env:
            - name: GEOATTN_BATCH_COUNT
              value: "8"
            # The run's memory limit, in bytes: the pod's request, under its limit by the margin a cost model
            # of the chunks needs (the run stays within 10% of what it is given: bench/results/out_of_core.md).
            - name: GEOATTN_MEMORY_LIMIT
              valueFrom:
                resourceFieldRef:
                  containerName: geoattn
                  resource: requests.memory
            # Chunks and answers in flight, about 60 bytes a point of the largest file.
            - name: GEOATTN_SCRATCH_DIR
              value: /scratch
            - name: GEOATTN_THREADS
              value: "2"
            - name: RUST_LOG
              value: info
          resources:
            requests:
              cpu: "2"
              memory: 3Gi
            limits:
              cpu: "2"
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: scans
              mountPath: /scans
            - name: scratch
              mountPath: /scratch
      volumes:
        - name: scans
          persistentVolumeClaim:
            claimName: geoattn-scans
        - name: scratch
          emptyDir:
            sizeLimit: 32Gi
