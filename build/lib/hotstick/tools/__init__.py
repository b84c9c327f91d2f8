"""The `hotstick` command and the benchmark scripts: thin layers that parse, call and write."""
