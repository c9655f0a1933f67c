"""Research tools that no role imports: the vectorised fast path, sweeps, benchmarks and the
bare prototypes of cmarl's message pattern."""
