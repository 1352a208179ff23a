"""Runtime plumbing under every stage: thread budgets and prefetching, CPU kernels, malloc tuning, fork safety, atomic files."""
