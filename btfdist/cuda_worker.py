"""``python -m btfdist.cuda_worker ARGS`` runs ``dask cuda worker ARGS``: one Dask worker per visible GPU.

dask-jobqueue starts a job's workers as ``python -m MODULE`` (its ``worker_command``), and dask-cuda's CLI
module has no ``__main__``; this is that entry point. It needs the GPU extra (``pip install 'btfdist[gpu]'``).
"""

from __future__ import annotations

import sys


def main(argv=None) -> None:
    """Run ``dask cuda worker`` with ``argv`` (default: this process's arguments)."""
    try:
        from dask_cuda.cli import cuda
    except ImportError:
        sys.exit("error: GPU workers need dask-cuda and CuPy: pip install 'btfdist[gpu]'")
    cuda.main(["worker", *(sys.argv[1:] if argv is None else argv)], prog_name="dask cuda")


if __name__ == "__main__":
    main()
