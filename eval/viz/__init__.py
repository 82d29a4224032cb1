"""starbench.eval.viz: the rerun viewer layer and the matplotlib figure helper."""
