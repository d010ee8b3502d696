# A lab cluster: connect to a running scheduler through its scheduler file (deploy/start-cluster.sbatch
# writes one). The output store must be on a file system that every worker can write (the workers write V).
btfdist:
  job:
    input: ~/btf/raw.zarr
    output: ~/btf/compressed.zarr
  compress:
    k: 120
    split-every: 4
  cluster:
    scheduler-file: ~/btfdist-scheduler.json
    timeout: 30
