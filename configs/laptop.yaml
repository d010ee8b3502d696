# A laptop: NumPy workers on a LocalCluster; smaller k for quick looks.
#   python jobs/compress.py configs/laptop.yaml      (or: btfdist compress --config configs/laptop.yaml)
btfdist:
  job:
    input: raw.zarr           # relative paths are taken from the working directory
    output: compressed.zarr
  compress:
    k: 64
  cluster:
    workers: 2
    threads-per-worker: 2
    memory-limit: 4GiB
