# A sweep planned with `trainer sweep plan --out /sweep ...` as a Kubernetes
# Indexed Job: pod K does the runs K*CHUNK .. (K+1)*CHUNK of the plan.
# Set `completions` to ceil(runs / CHUNK) (runs: `wc -l < plan.jsonl`) and
# CHUNK below to match. Runs are idempotent (finished ones are skipped,
# partial ones resumed), so a pod that fails is retried by the Job with
# `backoffLimitPerIndex`. When the Job completes:
#   trainer sweep collect --out /sweep
# The volume must hold the plan, the run folders and the datasets the plan
# names, at the paths it names, shared by every pod (ReadWriteMany);
# EMBED_SERVER replaces the plan's embed-server URL with the in-cluster one.
apiVersion: batch/v1
kind: Job
metadata:
  name: promptlam-sweep
spec:
  completionMode: Indexed
  completions: 100
  parallelism: 8
  backoffLimitPerIndex: 3
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: trainer
          image: promptlam/trainer:latest  # `make docker` builds it; push it to your registry and name that here
          env:
            - name: CHUNK
              value: "1"
            - name: EMBED_SERVER
              value: http://embed-server:8080
          command: ["/bin/sh", "-c"]
          args:
            - >-
              RUNS=$(wc -l < /sweep/plan.jsonl);
              START=$((JOB_COMPLETION_INDEX * CHUNK));
              END=$((START + CHUNK));
              if [ "$END" -gt "$RUNS" ]; then END=$RUNS; fi;
              exec trainer sweep run --out /sweep
              --index "$START..$END"
              --server "$EMBED_SERVER" --device auto
          resources:
            limits:
              nvidia.com/gpu: 1
          volumeMounts:
            - name: sweep
              mountPath: /sweep
      volumes:
        - name: sweep
          persistentVolumeClaim:
            claimName: promptlam-sweep
