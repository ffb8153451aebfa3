"""Benchmarks (``phalanx bench``): kernels against the references, the filter's
arithmetic, transport, and the tracker end to end.  Nothing in the product
imports this package."""
