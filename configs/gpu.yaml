# One machine with GPUs: a LocalCUDACluster, one worker per visible GPU, CuPy blocks.
btfdist:
  job:
    input: raw.zarr
    output: compressed.zarr
  compress:
    k: 120
    dtype: float32
  cluster:
    gpu: true
