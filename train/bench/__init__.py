"""The benchmarks, one module each; `cf-bench` (cli)."""
