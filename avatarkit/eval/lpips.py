"""LPIPS (Zhang et al. 2018, v0.1) with an AlexNet or VGG16 trunk, in plain torch.

Nothing is downloaded. The trunk reads a torchvision-format state dict (``features.0.weight``,
``features.0.bias``, ... as torchvision's ``alexnet`` / ``vgg16`` save them) from a path the
user gives; the five linear heads are the ``weights/v0.1/{alex,vgg}.pth`` files that the
``lpips`` package ships, read from its folder without importing it (importing it needs
torchvision). Where either is missing, :func:`load_lpips` returns None and a message that
says how to provide it.

The metric: both images go through ``(x - shift) / scale``, then the trunk; the activations
at five ReLUs are unit-normalised over channels, their squared difference is weighted per
channel by a head, averaged over pixels and summed over the five layers.
"""

from __future__ import annotations

import importlib.util
import os
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor, nn

from avatarkit.errors import AvatarkitError

#: Trunk layers in torchvision's ``features`` order: ("conv", in, out, kernel, stride, pad),
#: ("relu",) or ("pool", kernel, stride). Indices match the state-dict keys.
_ALEX = [("conv", 3, 64, 11, 4, 2), ("relu",), ("pool", 3, 2), ("conv", 64, 192, 5, 1, 2), ("relu",),
         ("pool", 3, 2), ("conv", 192, 384, 3, 1, 1), ("relu",), ("conv", 384, 256, 3, 1, 1), ("relu",),
         ("conv", 256, 256, 3, 1, 1), ("relu",)]  # fmt: skip


def _vgg16() -> list[tuple]:
    layers: list[tuple] = []
    cin = 3
    for block, (cout, n) in enumerate([(64, 2), (128, 2), (256, 3), (512, 3), (512, 3)]):
        if block:
            layers.append(("pool", 2, 2))
        for _ in range(n):
            layers += [("conv", cin, cout, 3, 1, 1), ("relu",)]
            cin = cout
    return layers


@dataclass(frozen=True)
class _Net:
    layers: list[tuple]
    taps: tuple[int, ...]  # indices of the ReLUs whose outputs are compared
    channels: tuple[int, ...]
    torchvision_file: str  # the file name torchvision's hub cache gives the weights
    min_side: int  # smallest image side the trunk accepts


NETS = {
    "alex": _Net(_ALEX, (1, 4, 7, 9, 11), (64, 192, 384, 256, 256), "alexnet-owt-7be5be79.pth", 31),
    "vgg": _Net(_vgg16(), (3, 8, 15, 22, 29), (64, 128, 256, 512, 512), "vgg16-397923af.pth", 16),
}
ENV_BACKBONE = {"alex": "AVATARKIT_LPIPS_ALEX", "vgg": "AVATARKIT_LPIPS_VGG"}
ENV_HEADS = "AVATARKIT_LPIPS_HEADS"
_SHIFT = (-0.030, -0.088, -0.188)
_SCALE = (0.458, 0.448, 0.450)


class LPIPS(nn.Module):
    """The LPIPS distance for one trunk; weights come from :meth:`load_weights`.

    Args:
        net: "alex" or "vgg".
    """

    def __init__(self, net: str):
        super().__init__()
        if net not in NETS:
            raise AvatarkitError(f"lpips net '{net}': expected one of {sorted(NETS)}")
        self.net, spec = net, NETS[net]
        mods: list[nn.Module] = []
        for layer in spec.layers[: spec.taps[-1] + 1]:
            if layer[0] == "conv":
                mods.append(nn.Conv2d(layer[1], layer[2], layer[3], stride=layer[4], padding=layer[5]))
            elif layer[0] == "relu":
                mods.append(nn.ReLU())
            else:
                mods.append(nn.MaxPool2d(layer[1], layer[2]))
        self.features = nn.Sequential(*mods)
        self.heads = nn.ParameterList([nn.Parameter(torch.zeros(c)) for c in spec.channels])  # cpu: load-time parameter, moved by .to(device)
        self.register_buffer("shift", torch.tensor(_SHIFT).view(1, 3, 1, 1))  # cpu: load-time buffer, moved by .to(device)
        self.register_buffer("scale", torch.tensor(_SCALE).view(1, 3, 1, 1))  # cpu: load-time buffer, moved by .to(device)
        self.requires_grad_(False)
        self.eval()

    @property
    def min_side(self) -> int:
        return NETS[self.net].min_side

    def load_weights(self, backbone: Path, heads: Path) -> None:
        """Reads the trunk's and the heads' state dicts; AvatarkitError names what is wrong."""
        state = _read_state(backbone)
        for name, param in self.features.state_dict().items():
            key = f"features.{name}"
            if key not in state:
                raise AvatarkitError(f"{backbone}: key '{key}' missing; expected a torchvision "
                                     f"{'AlexNet' if self.net == 'alex' else 'VGG16'} state dict")  # fmt: skip
            if tuple(state[key].shape) != tuple(param.shape):
                raise AvatarkitError(f"{backbone}: '{key}' has shape {list(state[key].shape)}, expected {list(param.shape)}")
            param.copy_(state[key])
        lins = _read_state(heads)
        for i, (head, c) in enumerate(zip(self.heads, NETS[self.net].channels)):
            key = next((k for k in (f"lin{i}.model.1.weight", f"lin{i}.model.0.weight") if k in lins), None)
            if key is None:
                raise AvatarkitError(f"{heads}: key 'lin{i}.model.1.weight' missing; expected the lpips v0.1 '{self.net}' heads")
            if lins[key].numel() != c:
                raise AvatarkitError(f"{heads}: '{key}' has shape {list(lins[key].shape)}, expected [1, {c}, 1, 1] "
                                     f"(heads of another trunk?)")  # fmt: skip
            head.copy_(lins[key].reshape(c))

    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        """Distances of image pairs.

        Args:
            x, y: images in the range the trunk expects ([-1, 1] for the LPIPS authors'
                convention). [B, 3, H, W]

        Returns:
            LPIPS per pair. [B]
        """
        if min(x.shape[-2:]) < self.min_side:
            raise AvatarkitError(f"LPIPS-{self.net} needs images at least {self.min_side} pixels on a side, "
                                 f"got {list(x.shape[-2:])}")  # fmt: skip
        h = (torch.cat([x, y]) - self.shift) / self.scale  # [2B, 3, H, W]
        total = x.new_zeros(x.shape[0])
        taps = iter(zip(NETS[self.net].taps, self.heads))
        tap, head = next(taps)
        for i, layer in enumerate(self.features):
            h = layer(h)
            if i == tap:
                f = h / (h.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)  # [2B, C, h, w]
                fx, fy = f.chunk(2)
                total = total + ((fx - fy) ** 2 * head.view(1, -1, 1, 1)).sum(1).mean((1, 2))  # [B]
                tap, head = next(taps, (None, None))
        return total


def _read_state(path: Path) -> dict[str, Tensor]:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise AvatarkitError(f"{path}: file missing") from None
    except Exception as exc:  # a pickle with objects, a truncated file, not a torch file
        raise AvatarkitError(f"{path}: not a readable torch state dict ({type(exc).__name__}: {exc})".split("\n")[0]) from None
    if isinstance(state, dict) and isinstance(state.get("state_dict"), dict):
        state = state["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, Tensor) for v in state.values()):
        raise AvatarkitError(f"{path}: expected a state dict (names to tensors), found {type(state).__name__}")
    return state


def _installed_heads_dir() -> Path | None:
    """``weights/v0.1`` of the installed lpips package, found without importing it."""
    spec = importlib.util.find_spec("lpips")
    if spec is None or not spec.submodule_search_locations:
        return None
    folder = Path(list(spec.submodule_search_locations)[0]) / "weights" / "v0.1"
    return folder if folder.is_dir() else None


def find_backbone(net: str, given: str | None) -> Path | None:
    """The trunk's weights: ``given``, else ``$AVATARKIT_LPIPS_{ALEX,VGG}``, else torch's hub cache."""
    for candidate in (given, os.environ.get(ENV_BACKBONE[net])):
        if candidate:
            return Path(candidate).expanduser()
    cached = Path(torch.hub.get_dir()) / "checkpoints" / NETS[net].torchvision_file
    return cached if cached.is_file() else None


def find_heads(net: str, given: str | None) -> Path | None:
    """The heads' file: ``given`` (file or folder), else ``$AVATARKIT_LPIPS_HEADS``, else the lpips package's."""
    for candidate in (given, os.environ.get(ENV_HEADS)):
        if candidate:
            path = Path(candidate).expanduser()
            return path / f"{net}.pth" if path.is_dir() else path
    folder = _installed_heads_dir()
    return folder / f"{net}.pth" if folder is not None and (folder / f"{net}.pth").is_file() else None


def how_to_provide(net: str, missing: str) -> str:
    """What to do when the ``missing`` part ("backbone" or "heads") of LPIPS-``net`` is absent."""
    if missing == "backbone":
        name = "AlexNet" if net == "alex" else "VGG16"
        return (f"LPIPS-{net} skipped: no {name} weights. Give a torchvision {name} state dict "
                f"({NETS[net].torchvision_file}, keys features.0.weight ...) with lpips.{net}=/path/to/file.pth "
                f"or {ENV_BACKBONE[net]}=/path, or place it in {Path(torch.hub.get_dir()) / 'checkpoints'}; "
                f"avatarkit never downloads weights")  # fmt: skip
    return (f"LPIPS-{net} skipped: no linear heads. Install the lpips package without its dependencies "
            f"(pip install --no-deps lpips; its weights/v0.1/{net}.pth is read, the package is not imported) "
            f"or give lpips.heads=/folder/with/{net}.pth or {ENV_HEADS}=/folder")  # fmt: skip


def load_lpips(net: str, backbone: str | None = None, heads: str | None = None) -> tuple[LPIPS | None, dict]:
    """LPIPS-``net`` ready to run, or None with the reason.

    Args:
        net: "alex" or "vgg".
        backbone: path of the trunk's state dict (None: environment, then torch's hub cache).
        heads: path of the heads' file or of a folder holding ``{net}.pth`` (None: environment,
            then the installed lpips package).

    Returns:
        The module (None when weights are absent) and a record for results.json: the files
        read, or ``skipped`` with the message saying how to provide them.
    """
    model = LPIPS(net)
    backbone_path, heads_path = find_backbone(net, backbone), find_heads(net, heads)
    if backbone_path is None:
        return None, {"net": net, "skipped": how_to_provide(net, "backbone")}
    if heads_path is None:
        return None, {"net": net, "skipped": how_to_provide(net, "heads")}
    model.load_weights(backbone_path, heads_path)
    return model, {"net": net, "backbone": str(backbone_path), "heads": str(heads_path)}
