# Kubernetes JobSet: N pods x 8 GPUs, one training process per pod. JAX auto-detects the
# coordinator from the JobSet environment; we pass it explicitly to be independent of versions.
# Apply:  kubectl apply -f launch/jobset.yaml   (edit image, replicas, workdir PVC first)
# Signals: the container's command is python itself, so Kubernetes' SIGTERM (pod deletion, node drain) reaches
# the training process: the processes agree on one step, checkpoint it and exit 0 within the grace period. A
# pod that fails fails its Job (backoffLimit 0) and the JobSet restarts every pod; a dead or stuck peer fails
# the others within AGRA_HEARTBEAT_TIMEOUT_S (JAX's 100 s) or AGRA_STEP_TIMEOUT_S (600 s). A run stopped by
# SIGTERM exits 0 and is not restarted (failurePolicy restarts failures only): apply the JobSet again to resume.
apiVersion: jobset.x-k8s.io/v1alpha2
kind: JobSet
metadata:
  name: agra-jax
spec:
  failurePolicy:
    maxRestarts: 3          # a restarted JobSet resumes from the latest complete checkpoint
  replicatedJobs:
    - name: workers
      replicas: 1
      template:
        spec:
          parallelism: 4    # number of hosts = AGRA_NUM_PROCESSES
          completions: 4
          backoffLimit: 0
          completionMode: Indexed
          template:
            spec:
              restartPolicy: Never
              terminationGracePeriodSeconds: 300   # SIGTERM -> checkpoint -> exit
              subdomain: agra-jax
              containers:
                - name: train
                  image: YOUR_REGISTRY/agra_jax:latest
                  command: ["python", "-m", "agra_jax.train",
                            "--config=configs/real.py", "--workdir=/workdir/agra"]
                  env:
                    - name: AGRA_COORDINATOR
                      value: "agra-jax-workers-0-0.agra-jax:1234"
                    - name: AGRA_NUM_PROCESSES
                      value: "4"
                    - name: AGRA_PROCESS_ID
                      valueFrom:
                        fieldRef:
                          fieldPath: metadata.annotations['batch.kubernetes.io/job-completion-index']
                  resources:
                    limits:
                      nvidia.com/gpu: 8
                  volumeMounts:
                    - {name: workdir, mountPath: /workdir}
              volumes:
                - name: workdir
                  persistentVolumeClaim: {claimName: agra-workdir}
