# One machine with GPUs: a LocalCUDACluster, one worker per visible GPU, CuPy blocks.
btfdist:
  compress:
    k: 120
    dtype: float32
  cluster:
    gpu: true
