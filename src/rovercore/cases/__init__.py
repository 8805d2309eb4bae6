"""Case studies: typed configs with the paper's values as defaults, and a run()."""
