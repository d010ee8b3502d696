# PBS Pro through dask-jobqueue: like slurm-gpu.yaml, with `select=1:ncpus=..:mem=..:ngpus=4` resources.
btfdist:
  job:
    input: /scratch/btf/raw.zarr
    output: /scratch/btf/compressed.zarr
  compress:
    k: 120
  cluster:
    host: 0.0.0.0
    timeout: 60
    jobqueue:
      system: pbs
      jobs: 2
      gpus-per-job: 4
      cores-per-job: 32
      memory-per-worker: 60GiB
      device-memory-limit: 70GiB
      walltime: "04:00:00"
      queue: gpu
      log-directory: ~/btfdist-logs
      environment:
        - source ~/btfdist-env/bin/activate
      python: python
      wait: 1800
