# A laptop: NumPy workers on a LocalCluster; smaller k for quick looks.
btfdist:
  compress:
    k: 64
  cluster:
    workers: 2
    threads-per-worker: 2
    memory-limit: 4GiB
