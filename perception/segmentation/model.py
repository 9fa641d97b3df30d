"""Mask R-CNN with a ResNet-FPN backbone (torchvision), in named presets.

Nine classes: background + the 8 of DESIGN.md (sim.format.CLASSES). No pretrained weights exist
here, so every preset trains from scratch: backbones use ordinary BatchNorm (torchvision's
default FrozenBatchNorm cannot learn from scratch) and every layer is trainable.

Loss = classification + box regression + mask BCE (paper eq. 1) plus the RPN's objectness and
box terms, as torchvision computes them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

NUM_CLASSES = 9  # background + 8 combat-unit classes


@dataclass(frozen=True)
class Preset:
    name: str
    backbone: str  # resnet18 | resnet50 | resnet101
    fpn_channels: int
    min_size: int  # network input: images are resized so the short side is min_size...
    max_size: int  # ...and the long side at most max_size
    anchor_sizes: tuple[int, ...]
    rpn_batch: int  # anchors sampled per image for the RPN loss
    roi_batch: int  # proposals sampled per image for the box / mask losses
    mask_head_channels: int
    box_fc: int
    detections_per_img: int = 50

    def to_dict(self) -> dict:
        return asdict(self)


PRESETS = {
    # small enough to train on 2 CPU cores (~2 s per step of 4 images at 320x240)
    "cpu-small": Preset("cpu-small", "resnet18", 128, 240, 320, (16, 32, 64, 128, 256), 128, 128, 128, 512),
    "resnet50": Preset("resnet50", "resnet50", 256, 480, 640, (16, 32, 64, 128, 256), 256, 256, 256, 1024),
    # the paper's backbone, for machines with a GPU
    "resnet101": Preset("resnet101", "resnet101", 256, 480, 640, (16, 32, 64, 128, 256), 256, 512, 256, 1024),
}


def get_preset(name: str | dict) -> Preset:
    if isinstance(name, dict):
        d = dict(name)
        d["anchor_sizes"] = tuple(d["anchor_sizes"])
        return Preset(**d)
    if name not in PRESETS:
        raise ValueError(f"unknown preset '{name}'; choose one of {', '.join(PRESETS)}")
    return PRESETS[name]


def build_model(preset: str | Preset | dict):
    """A torchvision MaskRCNN for the preset, randomly initialised."""
    import torch.nn as nn
    import torchvision
    from torchvision.models.detection import MaskRCNN
    from torchvision.models.detection.anchor_utils import AnchorGenerator
    from torchvision.models.detection.backbone_utils import BackboneWithFPN
    from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
    from torchvision.models.detection.mask_rcnn import MaskRCNNHeads, MaskRCNNPredictor
    from torchvision.ops.feature_pyramid_network import LastLevelMaxPool

    p = preset if isinstance(preset, Preset) else get_preset(preset)
    resnet = getattr(torchvision.models, p.backbone)(weights=None, norm_layer=nn.BatchNorm2d)
    expansion = 1 if p.backbone in ("resnet18", "resnet34") else 4
    in_channels = [64 * expansion * 2**i for i in range(4)]
    backbone = BackboneWithFPN(
        resnet,
        {f"layer{i + 1}": str(i) for i in range(4)},
        in_channels,
        p.fpn_channels,
        extra_blocks=LastLevelMaxPool(),
    )
    anchors = AnchorGenerator(sizes=tuple((s,) for s in p.anchor_sizes), aspect_ratios=((0.5, 1.0, 2.0),) * 5)
    C = p.fpn_channels
    model = MaskRCNN(
        backbone,
        num_classes=None,
        min_size=p.min_size,
        max_size=p.max_size,
        rpn_anchor_generator=anchors,
        rpn_batch_size_per_image=p.rpn_batch,
        box_batch_size_per_image=p.roi_batch,
        box_head=TwoMLPHead(C * 7 * 7, p.box_fc),
        box_predictor=FastRCNNPredictor(p.box_fc, NUM_CLASSES),
        box_detections_per_img=p.detections_per_img,
        mask_head=MaskRCNNHeads(C, [p.mask_head_channels] * 4, 1, norm_layer=nn.BatchNorm2d),
        mask_predictor=MaskRCNNPredictor(p.mask_head_channels, p.mask_head_channels, NUM_CLASSES),
    )
    return model


def count_parameters(model) -> int:
    return sum(x.numel() for x in model.parameters())
