"""Marker removal: pluggable inpainting backends and the two-pass driver."""
