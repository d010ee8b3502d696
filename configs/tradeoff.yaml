# The speed/accuracy sweep of `btfdist bench tradeoff` (btfdist/bench/tradeoff.py); small enough for 2 CPU cores
# (a few minutes). Every setting runs on every case; the peers run on each case with the same blocks.
tradeoff:
  n_blocks: 4                 # column blocks of block_pca (dask chunks of svd_compressed)
  blas_threads: 1             # BLAS threads (null: all); one measures the method, not a shared machine's load
  repeats: 2                  # each time is the least of this many runs (other work on the machine only adds)
  tf32: true                  # on CuPy, also run every float32 setting with TF32 products
  btf:                        # synthetic BTFs: every material with every noise level
    materials: [brick, grass]
    noise: [0.0, 0.01]
    size: 24                  # texels along y and x
    sampling:                 # views = lights = these rings (19 directions: m = 19 * 19 * 3 = 1083 rows)
      thetas: [0, 30, 60]
      counts: [1, 6, 12]
    k: 24
    seed: 0
  spectra:                    # matrices with known spectra: flat (gap ~1), power law 1/i, a gap of 10 at k
    kinds: [flat, power-law, gap]
    m: 600
    n: 3000
    rank: 200
    k: 24
    seed: 0
  sweep:
    grids:                    # every combination, on top of the default setting
      - {solver: [em, randomized], iters: [1, 2, 3, 4, 7, 15, 30], oversample: [0, 10, 20], tol: [null]}
      - {solver: [em], iters: [30], oversample: [0, 10, 20], tol: [1.0e-2, 1.0e-3, 1.0e-4, 1.0e-6]}
      - {solver: [em], iters: [4, 7, 15], oversample: [10, 20], tol: [1.0e-2, 1.0e-3, 1.0e-4]}
    variants:                 # one knob changed from the default
      - {v: one-pass}
      - {v: one-pass, oversample: 24}   # 2k local columns
      - {keep: 24}
      - {keep: 96}
      - {oversample: 30}
      - {split_every: 4}
      - {merge: sequential}
      - {dtype: float64}
      - {solver: exact}
      - {n_blocks: 1}
      - {n_blocks: 16}
    peers:                    # scikit-learn randomized_svd and dask svd_compressed, QR-normalized
      n_iter: [1, 2, 4, 7]
      oversample: [10]
