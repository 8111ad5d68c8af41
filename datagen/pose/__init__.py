"""Pose estimation and its measurement, in one place.

model, geometry, data, train  the compact RGB 6D pose estimator (zoom-in on the object's box)
metrics                       ADD, ADD-S, ADD-(S), AUC, rotation / translation errors
evaluate                      BOP results CSVs (ours, GDR-Net's, ZebraPose's) against a split's ground truth
"""
