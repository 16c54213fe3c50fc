"""PVNet (Peng et al., CVPR 2019): a ResNet-18 encoder at output stride 8 (dilated), a decoder
with skips back to full resolution, per-pixel segmentation and unit vectors to keypoints.

This is one multi-object network: its segmentation has ``1 + objects`` classes (0 = no object)
and it predicts ``2 * keypoints`` vector channels per object; a pixel's vectors are read from
the channels of the object its segmentation names. The encoder is written here in plain torch
(torchvision cannot be installed here) with ResNet-18's layout; ``width`` scales every channel
count (1.0 = ResNet-18's 64-128-256-512). It trains from scratch, or starts from a local
weights file (:func:`load_encoder_weights`).
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn
from torch.nn import functional as F


class BasicBlock(nn.Module):
    """ResNet's two 3x3 convolutions with a residual connection."""

    def __init__(self, cin: int, cout: int, stride: int = 1, dilation: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation=dilation, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, padding=dilation, dilation=dilation, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return F.relu(out + (x if self.downsample is None else self.downsample(x)))


def _layer(cin: int, cout: int, stride: int, dilation: int) -> nn.Sequential:
    return nn.Sequential(BasicBlock(cin, cout, stride, dilation), BasicBlock(cout, cout, 1, dilation))


def _conv_bn_relu(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout), nn.LeakyReLU(0.1, True))


class ResNet18Stride8(nn.Module):
    """ResNet-18 with layer3 and layer4 dilated (2 and 4) instead of strided: output stride 8,
    as PVNet sets it up. Returns the features at strides 2, 4 and 8."""

    def __init__(self, width: float = 1.0):
        super().__init__()
        c = [max(8, int(round(64 * width * m))) for m in (1, 1, 2, 4, 8)]
        self.channels = c
        self.conv1 = nn.Conv2d(3, c[0], 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(c[0])
        self.layer1 = _layer(c[0], c[1], 1, 1)
        self.layer2 = _layer(c[1], c[2], 2, 1)
        self.layer3 = _layer(c[2], c[3], 1, 2)
        self.layer4 = _layer(c[3], c[4], 1, 4)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x2 = F.relu(self.bn1(self.conv1(x)))
        x4 = self.layer1(F.max_pool2d(x2, 3, 2, 1))
        x8 = self.layer4(self.layer3(self.layer2(x4)))
        return x2, x4, x8


class PVNet(nn.Module):
    """Input (B, 3, H, W) colour in [0, 1] (H, W multiples of 8); output ``seg`` (B, 1 + K, H/2, W/2)
    logits and ``vertex`` (B, K * 2 * P, H/2, W/2) unit-vector fields (object k, keypoint p:
    channels ``(k * P + p) * 2 + (0, 1)`` = x, y), for K objects and P keypoints, at output
    stride 2: cell (i, j) is centred on input pixel coordinates (2j + 1, 2i + 1). PVNet's decoder
    goes on to full resolution; stopping at stride 2 saves its costliest layers (the ones at the
    most pixels), and an object still covers hundreds of cells to vote with."""

    OUTPUT_STRIDE = 2

    MEAN = (0.485, 0.456, 0.406)
    STD = (0.229, 0.224, 0.225)

    def __init__(self, objects: int, keypoints: int, width: float = 1.0, decoder: int = 64):
        """``decoder``: the decoder's channels at strides 4 and 2 (twice that at stride 8; PVNet:
        128 and 64): the head reads its 2 x P vector channels per object from these."""
        super().__init__()
        self.objects, self.keypoints = objects, keypoints
        self.encoder = ResNet18Stride8(width)
        c = self.encoder.channels
        d = int(decoder)
        self.head8 = nn.Sequential(nn.Conv2d(c[4], 2 * d, 3, 1, 1, bias=False), nn.BatchNorm2d(2 * d), nn.ReLU(True))
        self.up4 = _conv_bn_relu(2 * d + c[1], d)
        self.up2 = _conv_bn_relu(d + c[0], d)
        self.head = nn.Conv2d(d, 1 + objects + objects * keypoints * 2, 1)
        self.register_buffer("mean", torch.tensor(self.MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(self.STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = (image - self.mean) / self.std
        x2, x4, x8 = self.encoder(x)
        y = self.head8(x8)
        y = F.interpolate(y, size=x4.shape[-2:], mode="bilinear", align_corners=False)
        y = self.up4(torch.cat([y, x4], 1))
        y = F.interpolate(y, size=x2.shape[-2:], mode="bilinear", align_corners=False)
        y = self.head(self.up2(torch.cat([y, x2], 1)))
        return y[:, :1 + self.objects], y[:, 1 + self.objects:]


def load_encoder_weights(model: PVNet, path: Path) -> list[str]:
    """Initialise the encoder from a local safetensors file whose keys follow torchvision's
    ResNet-18 names (``conv1.weight``, ``layer1.0.bn1.running_mean``, ...). Tensors whose shape
    differs (another ``width``) or that the encoder lacks are skipped; returns the keys loaded.
    Raises FileNotFoundError naming the file when it is missing."""
    from safetensors.torch import load_file

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"train_pvnet.encoder_weights: no file {path}")
    own = model.encoder.state_dict()
    loaded = {k: v for k, v in load_file(str(path)).items() if k in own and own[k].shape == v.shape}
    model.encoder.load_state_dict(loaded, strict=False)
    return sorted(loaded)
