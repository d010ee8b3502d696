"""``python -m btfdist``: the same as the ``btfdist`` command."""

from .cli import main

if __name__ == "__main__":
    main()
