# The job environment on the GPU nodes: conda env create -f deploy/environment.yml (from the repository root),
# then `conda activate btfdist` in each job (configs/*-gpu.yaml: cluster.jobqueue.environment).
# The project is installed from this checkout with its GPU extra (CuPy, dask-cuda, nvCOMP for CUDA 12; use
# .[gpu-cuda13] on CUDA 13 drivers). Without conda: deploy/install-env.sh makes the same in a venv.
name: btfdist
channels:
  - conda-forge
dependencies:
  - python=3.11
  - pip
  - pip:
      - -e ..[gpu]
