"""`datagen export`: a dataset laid out for an external trainer (GDR-Net, GDRNPP, ZebraPose), with the
training targets those trainers otherwise make with a second renderer, computed from our exact geometry."""
