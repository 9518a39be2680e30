"""The paper's Table 1 on real data: every method for one target and backbone, over seeds."""
