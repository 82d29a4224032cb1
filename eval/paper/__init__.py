"""starbench.eval.paper: the seed paper's tables and figure regenerated (Table 2, Table 3,
Fig. 10, the centroid Cramer-Rao bound) and the studies built on them (rolling shutter)."""
