"""The prediction filter (paper Algorithm 1) as sequential Monte Carlo: particles, resampling,
the ratio posterior. Model (proposal, weighting) and algorithm (the loop) stay apart."""
