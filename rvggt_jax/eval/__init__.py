"""The paper's evaluation: dataset loaders and metrics matching the official code.

Metrics run on the host in NumPy/SciPy (float64 unless the official code's own float32
steps matter for parity); they take plain arrays, so they are tested on synthetic data.
"""
