"""Evaluation: metrics against truth and the bound, the seed's method as a
baseline, Monte-Carlo sweeps and receiver-layout planning."""
