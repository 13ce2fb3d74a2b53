"""hloc file layouts (features, matches, pairs, results, query lists) and the crash-safe HDF5 writer."""
