import os
import sys

import jax
import pytest

# Parity is defined in float32 with full-precision matmuls (DESIGN.md "Parity strategy").
jax.config.update("jax_default_matmul_precision", "highest")
sys.path.insert(0, os.path.dirname(__file__))


@pytest.fixture(scope="session")
def upstream_src():
    src = os.environ.get("STREAMVGGT_SRC")
    if not src:
        pytest.skip("STREAMVGGT_SRC is not set (path to an upstream StreamVGGT src/ folder)")
    return src
