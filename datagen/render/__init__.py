"""The only package that imports bpy: it realises scene descriptions in Blender and renders them."""
