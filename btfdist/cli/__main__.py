"""``python -m btfdist.cli``: the command line."""

from . import main

main()
