"""torchvision-layout trunks written out independently of avatarkit, for the LPIPS tests."""

from __future__ import annotations

from torch import nn

#: torchvision's ``features`` layer lists, written out here independently of avatarkit.
ALEX_FEATURES = [("conv", 3, 64, 11, 4, 2), ("relu",), ("pool", 3, 2), ("conv", 64, 192, 5, 1, 2), ("relu",),
                 ("pool", 3, 2), ("conv", 192, 384, 3, 1, 1), ("relu",), ("conv", 384, 256, 3, 1, 1), ("relu",),
                 ("conv", 256, 256, 3, 1, 1), ("relu",), ("pool", 3, 2)]  # fmt: skip
VGG_CFG = [64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512, "M"]
HEAD_CHANNELS = {"alex": [64, 192, 384, 256, 256], "vgg": [64, 128, 256, 512, 512]}


def vgg_features() -> list[tuple]:
    out, cin = [], 3
    for v in VGG_CFG:
        if v == "M":
            out.append(("pool", 2, 2))
        else:
            out += [("conv", cin, v, 3, 1, 1), ("relu",)]
            cin = v
    return out


def features(net: str) -> nn.Sequential:
    """A torchvision-layout ``features`` stack (random init)."""
    mods = []
    for layer in ALEX_FEATURES if net == "alex" else vgg_features():
        if layer[0] == "conv":
            mods.append(nn.Conv2d(layer[1], layer[2], layer[3], stride=layer[4], padding=layer[5]))
        elif layer[0] == "relu":
            mods.append(nn.ReLU(inplace=True))
        else:
            mods.append(nn.MaxPool2d(layer[1], layer[2]))
    return nn.Sequential(*mods)
