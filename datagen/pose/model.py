"""The network: a small CNN on the zoomed crop with one head of 9 outputs per object
(6D allocentric rotation, 2 centre offsets, 1 relative depth)."""
from __future__ import annotations

import torch
from torch import nn


def _block(cin, cout, stride):
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class PoseNet(nn.Module):
    def __init__(self, n_objects: int, width: int = 32):
        super().__init__()
        w = width
        self.features = nn.Sequential(_block(3, w, 2), _block(w, w, 1), _block(w, 2 * w, 2), _block(2 * w, 2 * w, 1),
                                      _block(2 * w, 4 * w, 2), _block(4 * w, 4 * w, 1), _block(4 * w, 8 * w, 2),
                                      nn.AdaptiveAvgPool2d(1), nn.Flatten())
        self.head = nn.Sequential(nn.Linear(8 * w, 256), nn.ReLU(inplace=True), nn.Linear(256, 9 * n_objects))
        self.n_objects = n_objects
        # start near the identity rotation, centred, at a typical relative depth
        with torch.no_grad():
            b = self.head[-1].bias.view(n_objects, 9)
            b.zero_()
            b[:, 0] = 1.0
            b[:, 4] = 1.0
            b[:, 8] = 1.0

    def forward(self, x: torch.Tensor, obj_index: torch.Tensor) -> torch.Tensor:
        out = self.head(self.features(x)).view(-1, self.n_objects, 9)
        return out[torch.arange(len(obj_index)), obj_index]
