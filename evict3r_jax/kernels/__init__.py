"""Pallas kernels for accelerators, each beside the reference it must equal (``layers.py``).

``flash_attention.flash_attention``: the streaming global attention of ``layers.blocked_attention`` (same
contract) with Evict3R's per-key statistic from the same kernel; checked on CPU in interpret mode
(``tests/test_kernels.py``). Import it from its module (``from evict3r_jax.kernels.flash_attention import
flash_attention``): this package does not re-export it, so the module name is never shadowed by the function.
"""
