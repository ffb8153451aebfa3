"""The SIR particle filter (seed chapter 2.3 and 4): the filter loop, the system
models (dynamics, constraints, the learned motion model) and resampling."""
