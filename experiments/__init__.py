"""Research tools run from the repository root (``python -m experiments.<tool>``): sweeps, AdaLAM on a dump, weight
averages. Not installed with the product, and not matcher options."""
