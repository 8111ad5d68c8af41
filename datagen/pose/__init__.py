"""A compact RGB 6D pose estimator (zoom-in on the object's box), trainer and predictor."""
