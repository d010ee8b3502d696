"""``btfdist`` as its console script runs it, with pass 2's projections W always in the scratch store.

For the tests that watch pass 2 by its scratch store, fill the disk while it is written, or kill a run and
find the store left behind: their stores are small, and W this small would otherwise stay in the client's
memory (:data:`btfdist.pipeline.pca.W_IN_MEMORY_BYTES`).
"""

import sys

if __name__ == "__main__":   # the LocalCluster's worker processes import this file again (multiprocessing spawn)
    import btfdist.pipeline.pca
    from btfdist.cli import main

    btfdist.pipeline.pca.W_IN_MEMORY_BYTES = -1
    sys.exit(main())
