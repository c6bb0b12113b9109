"""`python -m experiments.parity ...`: the parity commands of `rvggt_jax.parity` (kept
under this name, which the README and the checks of earlier releases use)."""

import sys

from rvggt_jax.parity import main

if __name__ == "__main__":
    sys.exit(main())
