"""datagen: 6D pose training data with tracking markers, and what the markers do to a pose estimator."""

__version__ = "0.1.0"
