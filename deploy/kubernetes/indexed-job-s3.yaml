# harl batch as a Kubernetes Indexed Job over a bucket: 4 shards, 2 at a time, reading
# recordings from and writing labelled logs to S3 (the same contract as
# indexed-job.yaml, with no volume). Needs the image built with the `cloud` feature
# (the Dockerfile's is).
#   kubectl apply -f deploy/kubernetes/indexed-job-s3.yaml
# s3://harl-fleet/manifest.txt holds one recording a line, or a prefix ending in `/`
# (e.g. s3://harl-fleet/recordings/2026-12-16/); outputs go to
# s3://harl-fleet/labelled/NAME.labelled.mcap and the reports to
# s3://harl-fleet/labelled/_reports/shard-I-of-4.json;
# `harl batch report s3://harl-fleet/labelled` merges them.
apiVersion: batch/v1
kind: Job
metadata:
  name: harl-label-s3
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
      # SIGTERM makes harl abort the upload in flight (its parts deleted) and exit 75.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: harl
          image: harl:latest
          imagePullPolicy: IfNotPresent
          args: ["batch", "--manifest", "s3://harl-fleet/manifest.txt", "--out", "s3://harl-fleet/labelled", "--threads", "2"]
          env:
            - name: HARL_SHARD_COUNT
              value: "4"
            - name: AWS_DEFAULT_REGION
              value: eu-central-1
          # AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY (and, for an S3-compatible store,
          # AWS_ENDPOINT_URL), from a Secret made beforehand:
          #   kubectl create secret generic harl-s3 --from-literal=AWS_ACCESS_KEY_ID=... \
          #     --from-literal=AWS_SECRET_ACCESS_KEY=...
          # (with IRSA or EKS Pod Identity, drop envFrom: harl takes the web identity
          # token from the environment those set).
          envFrom:
            - secretRef:
                name: harl-s3
          resources:
            requests:
              cpu: "2"
              memory: 1Gi
            limits:
              memory: 2Gi
