"""Benchmarks (`make bench`): each bench_*.py module has main() and prints lines ending in a ratio NN.Nx."""
