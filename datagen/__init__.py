"""datagen: 6D pose training data with tracking markers, and what the markers do to a pose estimator."""

__version__ = "0.1.0"

import sys as _sys

# sys.path before bpy extends it with Blender's script folders (which hold a pure-Python `bpy`
# package); worker processes start from this so they import the real bpy module.
SYS_PATH_BEFORE_BPY = list(_sys.path)
