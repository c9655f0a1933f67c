"""The recorder role: metrics.csv, the run's summary, the paper's two figures."""
