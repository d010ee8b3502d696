# btfdist defaults, read through dask.config (keys under `btfdist:`). Override with `--config FILE`
# (same layout), configs/*.yaml, or environment variables BTFDIST_<SECTION>__<KEY>, e.g.
# BTFDIST_COMPRESS__K=64. What each key accepts (type, range) is the table btfdist.config.OPTIONS.
btfdist:
  compress:
    k: 120              # components
    iters: 7            # EM-PCA iterations per block (the cap when tol is set)
    tol: null           # stop a block once its leading-k subspace moves less (sine of the angle); null = all iters
    oversample: 20      # extra columns per block: blocks hand k + oversample components to the merges
    solver: em          # per-block solver: em (the seed's), randomized (Halko), exact (dense SVD, small blocks)
    v: projection       # V by projection (second pass) or one-pass (block coordinates rotated, no second read)
    keep: null          # components kept by each merge; null = max(2k, k + oversample)
    split-every: 2      # children per node of the merge tree
    merge: tree         # merge order: tree, or sequential (the seed's)
    seed: 0             # seeds each block's random start with the block index
    block-cols: null    # texel columns per block; null = chosen from worker memory and k
    dtype: float32      # compute dtype of the large products (float32 or float64)
    overwrite: false    # replace an existing output store
    tf32: false         # GPU: float32 products on TF32 tensor cores
    reader: auto        # auto: read chunk files directly where the layout allows (btf/chunks.py); zarr: zarr-python
    checkpoint: true    # save finished block eigenspaces and merge nodes beside the output (.NAME.checkpoint/)
    resume: false       # continue from the checkpoint of an interrupted run instead of refusing to start
  cluster:
    workers: null       # LocalCluster worker processes; null = sized to the machine
    threads-per-worker: null
    memory-limit: auto  # per worker, e.g. "4GiB"; auto = machine memory / workers
    scheduler: null     # address of a running scheduler, e.g. tcp://10.0.0.5:8786
    scheduler-file: null
    gpu: false          # LocalCUDACluster, one worker per GPU, CuPy blocks
    timeout: 10         # seconds to wait for a scheduler before giving up
    progress: true      # text progress bars on stderr
    host: 127.0.0.1     # interface a LocalCluster's scheduler and workers listen on; 0.0.0.0 = every interface
    dashboard-address: null   # host:port of a LocalCluster's dashboard; null = a free port on `host`
    pause-timeout: 300  # seconds every worker may stay paused (out of memory) before the run fails
    jobqueue: null      # batch-system workers: a mapping (system: slurm or pbs, jobs, gpus-per-job, ...; deploy/README.md)
    tls-ca-file: null   # TLS: CA certificate (PEM) that signed the scheduler's and workers' certificates
    tls-cert: null      # TLS: this client's certificate (PEM)
    tls-key: null       # TLS: this client's private key (PEM)
  job:
    input: null         # raw BTF store a job compresses (`btfdist compress --config FILE` without RAW)
    output: null        # compressed store it writes
