"""Run plumbing: where work runs (executor), who may write an outputs folder (lock), injected faults for
tests (faults) and progress reporting (progress)."""
