"""``python -m weights_convert IN OUT [--preset streamvggt_1b]``: the same as ``evict3r-jax convert``."""

import sys

from evict3r_jax.cli import convert_main

if __name__ == "__main__":
    sys.exit(convert_main())
