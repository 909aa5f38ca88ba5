"""Pure computation for Concord: formats, windows, synthetic data, networks, concordance, metrics.

Nothing in this package imports the web or queue layers (``app``, ``worker``).
"""
