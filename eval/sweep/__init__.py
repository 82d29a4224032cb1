"""starbench.eval.sweep: parameter sweeps (the grammar, the runner, its reports, the Dask
cluster, output locking) and labelled datasets."""
