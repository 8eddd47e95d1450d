"""``python -m lexisg_jax.cli``: the ``lexisg`` command."""

import sys

from .dispatch import main

if __name__ == "__main__":
    sys.exit(main())
