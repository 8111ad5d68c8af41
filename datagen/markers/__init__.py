"""Markers, from where they sit to the masks that remove them.

placement  random marker spheres on a host's surface (render time)
positions  a user's marker positions file (motion capture, object or world frame)
masks      projection of marker spheres into an image, visibility against depth, dilation
stage      `datagen masks`: M0/M4/M8 for every image of a dataset
"""
