from collections import OrderedDict

import torch
from torch import nn
from torchvision.models.detection import FCOS
from torchvision.models.detection.anchor_utils import AnchorGenerator

from loop_core.hookspecs import hookimpl

CONFIG = {"channels": 32, "image_size": 128}


class TinyBackbone(nn.Module):
    """Three stride-2 convolutions: one feature map at stride 8."""

    def __init__(self, channels):
        super().__init__()
        layers, c_in = [], 3
        for _ in range(3):
            layers += [nn.Conv2d(c_in, channels, 3, 2, 1), nn.BatchNorm2d(channels), nn.ReLU()]
            c_in = channels
        self.body = nn.Sequential(*layers)
        self.out_channels = channels

    def forward(self, x):
        return OrderedDict([("0", self.body(x))])


class FcosTiny(FCOS):
    def backbone_parameters(self):  # frozen during LOOP's first epochs
        return self.backbone.parameters()


def build_fcos_tiny(num_classes, cfg):
    anchors = AnchorGenerator(sizes=((32,),), aspect_ratios=((1.0,),))
    return FcosTiny(TinyBackbone(cfg["channels"]), num_classes, anchor_generator=anchors,
                    min_size=cfg["image_size"], max_size=cfg["image_size"])


@hookimpl
def loop_register_plugins(registry):
    registry.add("fcos_tiny", build_fcos_tiny, CONFIG, kind="detector")
