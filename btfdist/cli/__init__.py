"""``btfdist`` command line: a thin click layer over the library.

Contract: ``--help`` on every command; exit 0 on success; bad input exits non-zero with one line
``error: ...`` on stderr and no traceback. SIGINT (Ctrl-C) and SIGTERM stop a command the same way, after
its temporaries are removed: one line ``error: interrupted`` (exit 130) or ``error: interrupted (SIGTERM)``
(exit 143 = 128 + 15). The group and that contract are :mod:`.group`; the commands are :mod:`.data` (synth,
show, decode, imports and exports), :mod:`.compress` (compress, evaluate), :mod:`.view` (render, view),
:mod:`.demo` and :mod:`.bench`;
their options come from :data:`btfdist.config.OPTIONS` (:mod:`.options`).
"""

from . import bench, compress, data, demo, view  # noqa: F401  (each adds its commands to the group)
from .group import cluster_options, job_paths, main

__all__ = ["cluster_options", "job_paths", "main"]

if __name__ == "__main__":
    main()
