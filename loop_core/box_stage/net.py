"""The box stage's network: a detection's oriented crop in, the deltas to its part's box out.

A small convolutional network over a ``(3, CROP_H, CROP_W)`` crop (:mod:`loop_core.box_stage.
crops`); the features keep their layout (flattened, not pooled: where the part's ends and sides
lie in the crop is the answer). The deltas are blind to the detection's class (a class
embedding beside the features did no better on the Rokey photographs: test mAP 0.824 against
0.848, one-off runs). With ``num_classes`` the same features also say which class the crop
shows (logits after the deltas), which the stage uses to rescore each detection. About 1.2 M
parameters, 4.7 MB in float32.
"""

from __future__ import annotations

import torch
from torch import nn

from loop_core.box_stage.crops import CROP_H, CROP_W

#: The deltas' scales: the network predicts ``delta / DELTA_SCALE`` (each of order one).
DELTA_SCALE = (0.08, 0.3, 0.12, 0.25, 0.1)
CHANNELS = (32, 32, 64, 64, 128, 128, 128)
STRIDES = (2, 1, 2, 1, 2, 1, 2)
HIDDEN = 256


def _block(cin: int, cout: int, stride: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


class BoxNet(nn.Module):
    """``(N, 3, CROP_H, CROP_W)`` float crops (:func:`normalise`) -> ``(N, 5 + num_classes)``:
    the deltas in units of :data:`DELTA_SCALE`, then the class logits (none when
    ``num_classes`` is 0)."""

    def __init__(self, num_classes: int = 0):
        super().__init__()
        self.num_classes = int(num_classes)
        layers, cin = [], 3
        for cout, stride in zip(CHANNELS, STRIDES):
            layers.append(_block(cin, cout, stride))
            cin = cout
        self.features = nn.Sequential(*layers)
        down = 1
        for stride in STRIDES:
            down *= stride
        flat = cin * (CROP_H // down) * (CROP_W // down)
        self.hidden = nn.Sequential(nn.Flatten(), nn.Linear(flat, HIDDEN), nn.ReLU(inplace=True))
        self.out = nn.Linear(HIDDEN, 5 + self.num_classes)

    def forward(self, crops: torch.Tensor) -> torch.Tensor:
        return self.out(self.hidden(self.features(crops)))


def normalise(crops) -> torch.Tensor:
    """``(N, CROP_H, CROP_W, 3)`` float (or uint8) BGR crops -> the network's float input."""
    x = torch.as_tensor(crops).float()
    return x.permute(0, 3, 1, 2).sub(128.0).div(64.0).contiguous()
