# harl batch as a Kubernetes Indexed Job: 4 shards, 2 at a time, over recordings on a
# shared volume. Each pod is one shard: its index comes from JOB_COMPLETION_INDEX and the
# shard count from HARL_SHARD_COUNT, which must equal `completions`.
#   kubectl apply -f deploy/kubernetes/indexed-job.yaml
# The volume holds /data/manifest.txt (one recording a line, or a folder) and receives
# /data/labelled/NAME.labelled.mcap and /data/labelled/_reports/shard-I-of-4.json;
# `harl batch report /data/labelled` merges the reports.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: harl-data
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 100Gi
---
apiVersion: batch/v1
kind: Job
metadata:
  name: harl-label
spec:
  completionMode: Indexed
  completions: 4
  parallelism: 2
  # A shard that fails is retried on its own, up to twice; others go on.
  backoffLimitPerIndex: 2
  maxFailedIndexes: 4
  # harl batch's exit statuses (README "Batch runs"): 2, a configuration or manifest
  # error, fails the whole job; 3, bad recordings (listed in the shard's report), fails
  # that index without retrying; 75, stopped or a transient failure, counts towards the
  # index's retries; a pod evicted or preempted is not counted at all.
  podFailurePolicy:
    rules:
      - action: FailJob
        onExitCodes:
          containerName: harl
          operator: In
          values: [2]
      - action: FailIndex
        onExitCodes:
          containerName: harl
          operator: In
          values: [3]
      - action: Count
        onExitCodes:
          containerName: harl
          operator: In
          values: [75]
      - action: Ignore
        onPodConditions:
          - type: DisruptionTarget
  template:
    spec:
      restartPolicy: Never
      # SIGTERM makes harl remove the recording in flight and exit 75 at once.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: harl
          image: harl:latest
          imagePullPolicy: IfNotPresent
          args: ["batch", "--manifest", "/data/manifest.txt", "--out", "/data/labelled", "--threads", "2"]
          env:
            - name: HARL_SHARD_COUNT
              value: "4"
          resources:
            requests:
              cpu: "2"
              memory: 1Gi
            limits:
              memory: 2Gi
          volumeMounts:
            - name: data
              mountPath: /data
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: harl-data
