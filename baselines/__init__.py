"""srdp-bench baselines (the ``srdp_bench.baselines`` package): policies to compare against."""
