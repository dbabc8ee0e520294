"""A torchvision-layout ResNet-18 in plain PyTorch (torchvision itself is not a dependency).

Used as the independent reference for the ImageNet weight loader's parity test (tests/test_torch_weights.py)
and as the peer in `bin/bench` (ours against torch on the paper's dominant backbone). Needs the optional
torch extra: `pip install -e '.[torch]'` (torch==2.13.0).
"""
from __future__ import annotations

import torch
from torch import nn as tnn


class TorchBasicBlock(tnn.Module):
  expansion = 1

  def __init__(self, inplanes, planes, stride=1):
    super().__init__()
    self.conv1 = tnn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
    self.bn1 = tnn.BatchNorm2d(planes)
    self.relu = tnn.ReLU(inplace=True)
    self.conv2 = tnn.Conv2d(planes, planes, 3, 1, 1, bias=False)
    self.bn2 = tnn.BatchNorm2d(planes)
    self.downsample = None
    if stride != 1 or inplanes != planes:
      self.downsample = tnn.Sequential(tnn.Conv2d(inplanes, planes, 1, stride, bias=False),
                                       tnn.BatchNorm2d(planes))

  def forward(self, x):
    identity = x if self.downsample is None else self.downsample(x)
    out = self.relu(self.bn1(self.conv1(x)))
    out = self.bn2(self.conv2(out))
    return self.relu(out + identity)


class TorchResNet18(tnn.Module):
  """torchvision.models.resnet18's module tree and parameter names (state dicts load unchanged)."""

  def __init__(self, num_classes=1000):
    super().__init__()
    self.conv1 = tnn.Conv2d(3, 64, 7, 2, 3, bias=False)
    self.bn1 = tnn.BatchNorm2d(64)
    self.relu = tnn.ReLU(inplace=True)
    self.maxpool = tnn.MaxPool2d(3, 2, 1)
    self.inplanes = 64
    self.layer1 = self._make_layer(64, 1)
    self.layer2 = self._make_layer(128, 2)
    self.layer3 = self._make_layer(256, 2)
    self.layer4 = self._make_layer(512, 2)
    self.avgpool = tnn.AdaptiveAvgPool2d((1, 1))
    self.fc = tnn.Linear(512, num_classes)

  def _make_layer(self, planes, stride):
    blocks = [TorchBasicBlock(self.inplanes, planes, stride), TorchBasicBlock(planes, planes, 1)]
    self.inplanes = planes
    return tnn.Sequential(*blocks)

  def features(self, x):
    """The pooled 512-d features (torchvision's forward up to, not including, fc)."""
    x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
    x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
    return torch.flatten(self.avgpool(x), 1)

  def forward(self, x):
    return self.fc(self.features(x))
