# A running scheduler by its address (`dask scheduler --host NODE --port 8786`, or deploy/start-cluster.sh).
btfdist:
  job:
    input: ~/btf/raw.zarr
    output: ~/btf/compressed.zarr
  compress:
    k: 120
  cluster:
    scheduler: tcp://10.0.0.5:8786
    timeout: 30
