# The sweep of `btfdist bench tradeoff` sized for one GPU (python jobs/tradeoff.py --backend cupy --config
# configs/tradeoff-gpu.yaml): the same knobs on larger cases, so that the products, not kernel launches,
# dominate the GPU times. Every float32 setting also runs with TF32 products. The peers and the exact
# references run on the host's cores (not measured here: expect several minutes for the references).
tradeoff:
  n_blocks: 4
  blas_threads: null          # the host's BLAS may use every core (references and peers)
  repeats: 2
  tf32: true
  btf:
    materials: [brick, grass]
    noise: [0.0, 0.01]
    size: 48                  # 2304 texels
    sampling:                 # views = lights = 43 directions: m = 43 * 43 * 3 = 5547 rows
      thetas: [0, 15, 30, 45, 60]
      counts: [1, 6, 12, 12, 12]
    k: 64
    seed: 0
  spectra:
    kinds: [flat, power-law, gap]
    m: 4000
    n: 16000
    rank: 600
    k: 64
    seed: 0
  sweep:
    grids:
      - {solver: [em, randomized], iters: [1, 2, 3, 4, 7, 15, 30], oversample: [0, 10, 20], tol: [null]}
      - {solver: [em], iters: [30], oversample: [0, 10, 20], tol: [1.0e-2, 1.0e-3, 1.0e-4, 1.0e-6]}
      - {solver: [em], iters: [4, 7, 15], oversample: [10, 20], tol: [1.0e-2, 1.0e-3, 1.0e-4]}
    variants:
      - {v: one-pass}
      - {v: one-pass, oversample: 64}
      - {keep: 64}
      - {keep: 256}
      - {oversample: 30}
      - {split_every: 4}
      - {merge: sequential}
      - {dtype: float64}
      - {n_blocks: 1}
      - {n_blocks: 16}
    peers:
      n_iter: [1, 2, 4, 7]
      oversample: [10]
