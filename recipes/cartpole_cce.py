"""Offline CCE on gymnasium's CartPole-v1 with a cost from a torchrl transform, checked by Monte Carlo.

The figure (its settings, runs, plot and printed lines) is :mod:`safe_cce.figures.cartpole_cce`;
this script runs it: ``python -m recipes.cartpole_cce --help``.
"""
from safe_cce.figures.cartpole_cce import main

if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
