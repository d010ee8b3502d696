"""Run a compression from a config file: ``python jobs/compress.py CONFIG.yaml [options of btfdist compress]``.

The config names the input and output (section ``job``), the method's options (section ``compress``) and the
cluster (section ``cluster``: a LocalCluster, a scheduler address or file, or batch-system workers through
``jobqueue``); see ``configs/`` for one file per kind of cluster. This is ``btfdist compress --config
CONFIG.yaml`` (the same code: options given after CONFIG override the file, e.g. ``--resume``), as a script a
batch job or a cron entry can call.
"""

import sys

from btfdist.cli import main   # btfdist installed (deploy/install-env.sh) or on PYTHONPATH


def run(argv: list[str]) -> None:
    """Parse ``CONFIG [options]`` and run ``btfdist compress --config CONFIG [options]`` (exits)."""
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__.strip())
        sys.exit(0 if argv else 2)
    config, rest = argv[0], argv[1:]
    main(["compress", "--config", config, *rest], prog_name="jobs/compress.py")


if __name__ == "__main__":
    run(sys.argv[1:])
