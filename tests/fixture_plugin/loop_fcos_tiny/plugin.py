from collections import OrderedDict

import torch
from torch import nn
from torchvision.models.detection import FCOS
from torchvision.models.detection.anchor_utils import AnchorGenerator

from loop_core.hookspecs import hookimpl
from loop_core.kit.formats import Format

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
    # random weights: not frozen (set backbone_is_pretrained = True for a pretrained one)
    def backbone_parameters(self):
        return self.backbone.parameters()


def build_fcos_tiny(num_classes, cfg):
    anchors = AnchorGenerator(sizes=((32,),), aspect_ratios=((1.0,),))
    return FcosTiny(TinyBackbone(cfg["channels"]), num_classes, anchor_generator=anchors,
                    min_size=cfg["image_size"], max_size=cfg["image_size"])


@hookimpl
def loop_register_plugins(registry):
    registry.add("fcos_tiny", build_fcos_tiny, CONFIG, kind="detector")


@hookimpl
def loop_config_dirs():
    return ["pkg://loop_fcos_tiny.conf"]  # conf/detector/fcos_small.yaml


@hookimpl
def loop_dataset_formats():
    from loop_fcos_tiny import obb_csv

    return {"obb_csv": Format("obb_csv", obb_csv.read, obb_csv.write,
                              "one labels.csv: scene,image,width,height,class,cx,cy,w,h,theta",
                              sniff=obb_csv.sniff)}
