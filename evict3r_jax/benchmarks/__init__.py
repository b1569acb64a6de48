"""Benchmarks that print figures (never timed tests): the streaming step against upstream (``streaming``), a
per-component breakdown of one step on both sides (``breakdown``), cache memory and latency against frames per
policy and budget (``cache``), and the GPU long-stream script (``gpu_stream``)."""
