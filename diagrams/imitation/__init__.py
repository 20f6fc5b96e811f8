"""Imitation stages for any task: demonstrations from the expert (with DART noise) and cloning
them into a Bayesian policy."""
