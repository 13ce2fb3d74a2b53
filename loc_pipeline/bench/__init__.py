"""Benchmarks: kernels and the match stage (``python -m loc_pipeline.bench``), map size (``--scale``) and
bf16 agreement (``loc_pipeline.bench.amp``). They write only where ``--out`` says."""
