# SLURM through dask-jobqueue: this process runs the scheduler (on a login node), and submits 2 jobs of 4 GPUs
# each; every job runs one `dask cuda worker`, i.e. one Dask worker per GPU (deploy/README.md).
btfdist:
  job:
    input: /scratch/btf/raw.zarr          # on a file system that the login node and every GPU node share
    output: /scratch/btf/compressed.zarr
  compress:
    k: 120
  cluster:
    host: 0.0.0.0                         # the scheduler must be reachable from the compute nodes
    timeout: 60
    jobqueue:
      system: slurm
      jobs: 2
      gpus-per-job: 4                     # --gres=gpu:4, one worker per GPU
      cores-per-job: 32
      memory-per-worker: 60GiB            # host memory limit of each GPU worker
      device-memory-limit: 70GiB          # where dask-cuda starts spilling GPU memory
      walltime: "04:00:00"
      queue: gpu
      log-directory: ~/btfdist-logs
      environment:                        # run first in each job: the project with its GPU extra
        - source ~/btfdist-env/bin/activate
      python: python
      wait: 1800                          # seconds to wait in the queue for the first worker
