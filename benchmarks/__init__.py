"""granjax benchmarks: `python -m benchmarks.run [--quick]` writes benchmarks/RESULTS.md."""
