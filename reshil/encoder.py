"""The frozen visual encoder: a ResNet (the paper's ResNet-10 by default) that turns each
camera image into a 512-feature vector, once per image, when a step is collected.

    encoder = load_encoder("resnet10t.pth")       # a torchvision- or timm-layout state dict
    features = encoder(images)                     # uint8 [..., H, W, 3] -> float32 [..., 512]

``ResNetEncoder`` is a basic-block ResNet whose module names are torchvision's
(``conv1``, ``bn1``, ``layer1.0.conv1``, ...), so torchvision's and timm's state dicts load
into it as they are: torchvision's ResNet-18/34 and a ResNet-10 in its layout (one block
per stage), and timm's ResNet variants with a deep 3x3 stem (``conv1.0``, ``conv1.3``,
``conv1.6``) and average-pooled shortcuts (``downsample.1``, ``downsample.2``), of which
``resnet10t`` is timm's ResNet-10. The architecture is read off the file's tensor shapes;
the classifier (``fc``) is dropped. Images are scaled to [0, 1] and normalised with
ImageNet's channel statistics (the ones such checkpoints were trained with), and the last
stage's map is averaged over space.

The encoder is frozen: evaluation mode (BatchNorm uses its running statistics), no
gradients. Its ``fingerprint`` (a digest of its architecture and weights) names it in the
caches of demonstrations and base policies made with it.
"""

from __future__ import annotations

import hashlib
import json
import pathlib
import re
from typing import Callable

import torch
from torch import nn

from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import Transform

from reshil import files
from reshil.settings import EncoderConfig

# ImageNet's per-channel statistics of RGB in [0, 1]: what torchvision's and timm's
# ResNet checkpoints expect at their input.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
ENCODER_FORMAT = "reshil-encoder-1"  # the files this project writes (the default encoder)
# Prefixes a training framework puts before the backbone's own names.
WRAPPER_PREFIXES = ("module.", "model.", "backbone.", "encoder.", "visual.")


class BasicBlock(nn.Module):
    """ResNet's basic block: two 3x3 convolutions and a shortcut (a strided 1x1
    convolution, after a 2x2 average pool where ``pooled_shortcut``, when the shape
    changes)."""

    def __init__(self, in_channels: int, channels: int, stride: int, *,
                 pooled_shortcut: bool) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, channels, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(channels)
        self.conv2 = nn.Conv2d(channels, channels, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(channels)
        self.downsample = None
        if stride != 1 or in_channels != channels:
            if pooled_shortcut:  # timm's avg_down: pool, then a 1x1 conv at stride 1
                pool = (nn.AvgPool2d(2, stride, ceil_mode=True, count_include_pad=False)
                        if stride != 1 else nn.Identity())
                self.downsample = nn.Sequential(
                    pool, nn.Conv2d(in_channels, channels, 1, bias=False),
                    nn.BatchNorm2d(channels))
            else:
                self.downsample = nn.Sequential(
                    nn.Conv2d(in_channels, channels, 1, stride, bias=False),
                    nn.BatchNorm2d(channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shortcut = x if self.downsample is None else self.downsample(x)
        out = torch.relu(self.bn1(self.conv1(x)))
        return torch.relu(self.bn2(self.conv2(out)) + shortcut)


class ResNetEncoder(nn.Module):
    """A basic-block ResNet without its classifier, frozen, on uint8 images.

    Args:
      blocks: blocks per stage; (1, 1, 1, 1) is ResNet-10, (2, 2, 2, 2) ResNet-18.
      widths: channels per stage.
      stem: the stem's channels: one entry for torchvision's 7x7 convolution, three for a
        deep stem of 3x3 convolutions (timm's ``resnet10t``: 24, 32, 64).
      pooled_shortcut: shortcuts average-pool then convolve (timm's ``avg_down``).
    """

    def __init__(self, blocks: tuple[int, ...] = (1, 1, 1, 1),
                 widths: tuple[int, ...] = (64, 128, 256, 512), *,
                 stem: tuple[int, ...] = (64,), pooled_shortcut: bool = False) -> None:
        super().__init__()
        if len(blocks) != len(widths) or not blocks or min(blocks) < 1:
            raise ValueError(f"blocks and widths need one entry per stage, each >= 1; got "
                             f"{blocks} and {widths}")
        if len(stem) not in (1, 3):
            raise ValueError(f"stem is one width (a 7x7 conv) or three (a deep 3x3 stem), "
                             f"got {stem}")
        self.architecture = {"blocks": list(blocks), "widths": list(widths),
                             "stem": list(stem), "pooled_shortcut": bool(pooled_shortcut)}
        if len(stem) == 1:
            self.conv1 = nn.Conv2d(3, stem[0], 7, 2, 3, bias=False)
        else:  # timm's names: conv1.0, conv1.1 (norm), conv1.3, conv1.4, conv1.6
            self.conv1 = nn.Sequential(
                nn.Conv2d(3, stem[0], 3, 2, 1, bias=False), nn.BatchNorm2d(stem[0]), nn.ReLU(),
                nn.Conv2d(stem[0], stem[1], 3, 1, 1, bias=False), nn.BatchNorm2d(stem[1]),
                nn.ReLU(), nn.Conv2d(stem[1], stem[2], 3, 1, 1, bias=False))
        self.bn1 = nn.BatchNorm2d(stem[-1])
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        channels = stem[-1]
        for stage, (count, width) in enumerate(zip(blocks, widths)):
            layer = []
            for index in range(count):
                stride = 2 if stage > 0 and index == 0 else 1
                layer.append(BasicBlock(channels, width, stride,
                                        pooled_shortcut=pooled_shortcut))
                channels = width
            self.add_module(f"layer{stage + 1}", nn.Sequential(*layer))
        self.stages = len(blocks)
        self.features = channels
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).reshape(3, 1, 1),
                             persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).reshape(3, 1, 1),
                             persistent=False)

    def forward_maps(self, x: torch.Tensor) -> torch.Tensor:
        """The last stage's map of normalised float images ``[N, 3, H, W]``."""
        x = self.maxpool(torch.relu(self.bn1(self.conv1(x))))
        for stage in range(self.stages):
            x = getattr(self, f"layer{stage + 1}")(x)
        return x

    def prepare(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 ``[N, H, W, 3]`` -> normalised float ``[N, 3, H, W]``."""
        x = images.permute(0, 3, 1, 2).float().div_(255.0)
        return (x - self.mean) / self.std

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 images ``[..., H, W, 3]`` -> features ``[..., self.features]``."""
        if images.dtype != torch.uint8 or images.shape[-1] != 3 or images.dim() < 3:
            raise ValueError(f"the encoder takes uint8 images [..., H, W, 3], got "
                             f"{images.dtype} {tuple(images.shape)}")
        batch = images.shape[:-3]
        flat = images.reshape(-1, *images.shape[-3:])
        features = self.forward_maps(self.prepare(flat)).mean(dim=(-2, -1))
        return features.reshape(*batch, self.features)

    def freeze(self) -> ResNetEncoder:
        """Evaluation mode for good, no gradients: the encoder's weights never change."""
        self.frozen = True
        self.eval()
        self.requires_grad_(False)
        # Channels-last weights: oneDNN's convolutions then take the images in the layout
        # they come in (rendered H x W x 3, which ``prepare`` only permutes) with no reorder
        # between layers. Measured here on one thread: a step's 2-3 images encode 1.18-1.27x
        # faster, to the same features to the bit (benchmarks/env_speed.py).
        self.to(memory_format=torch.channels_last)
        return self

    def train(self, mode: bool = True) -> ResNetEncoder:
        """A parent's ``.train()`` leaves a frozen encoder in evaluation mode."""
        return super().train(mode and not getattr(self, "frozen", False))

    def fingerprint(self) -> str:
        """16 hex digits of a SHA-256 over the architecture and every weight and running
        statistic (what the features depend on): what names the encoder in caches."""
        digest = hashlib.sha256(json.dumps(self.architecture, sort_keys=True).encode())
        for name, tensor in sorted(self.state_dict().items()):
            if name.endswith("num_batches_tracked"):  # a training counter, not a weight
                continue
            digest.update(name.encode())
            digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
        return digest.hexdigest()[:16]


# ------------------------------------------------------------------------- transform

def feature_key(camera: str) -> str:
    """The entry that holds the features of ``camera``'s image."""
    return f"{camera}_features"


class EncodeImages(Transform):
    """Replaces each camera image (uint8 ``[..., H, W, 3]``) by its frozen encoder's
    features (float32 ``[..., F]``, under ``feature_key(camera)``), at every reset and
    step: the encoder runs once per image, when the step is made, and nothing downstream
    (buffers, losses, datasets) sees or re-encodes an image.

    All of a step's cameras go through the encoder as one batch. The images are removed
    unless ``keep_images``.
    """

    def __init__(self, encoder: ResNetEncoder, cameras: list[str], *,
                 keep_images: bool = False) -> None:
        if not cameras:
            raise ValueError("EncodeImages needs at least one camera key")
        super().__init__(in_keys=list(cameras), out_keys=[feature_key(c) for c in cameras])
        self.encoder = encoder.freeze()
        self.keep_images = keep_images

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        images = torch.stack([next_tensordict.get(key) for key in self.in_keys], dim=-4)
        with torch.no_grad():
            features = self.encoder(images)
        for index, (camera, key) in enumerate(zip(self.in_keys, self.out_keys)):
            next_tensordict.set(key, features[..., index, :])
            if not self.keep_images:
                next_tensordict.del_(camera)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
               ) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for camera, key in zip(self.in_keys, self.out_keys):
            image = observation_spec[camera]
            observation_spec[key] = Unbounded(
                shape=(*image.shape[:-3], self.encoder.features), dtype=torch.float32,
                device=image.device)
            if not self.keep_images:
                del observation_spec[camera]
        return observation_spec


# ---------------------------------------------------------- the default's pretraining

SHIFT_PX = 4  # random shift of each view (DrQ's +-4 px at 84 px): features robust to it


def random_shift(images: torch.Tensor, pad: int, generator: torch.Generator) -> torch.Tensor:
    """Each image of ``[N, C, H, W]`` moved by up to ``pad`` pixels in x and y (edges
    replicated), drawn from ``generator``."""
    n, _, height, width = images.shape
    padded = torch.nn.functional.pad(images, (pad,) * 4, mode="replicate")
    dx = torch.randint(0, 2 * pad + 1, (n,), generator=generator)
    dy = torch.randint(0, 2 * pad + 1, (n,), generator=generator)
    rows = (dy.reshape(n, 1) + torch.arange(height)).reshape(n, 1, height, 1)
    cols = (dx.reshape(n, 1) + torch.arange(width)).reshape(n, 1, 1, width)
    index = torch.arange(n).reshape(n, 1, 1, 1)
    channel = torch.arange(images.shape[1]).reshape(1, -1, 1, 1)
    return padded[index, channel, rows, cols]


def contrastive_loss(first: torch.Tensor, second: torch.Tensor, temperature: float
                     ) -> torch.Tensor:
    """SimCLR's NT-Xent: row i of ``first`` and of ``second`` are two views of one moment
    (positives); every other row of both is a negative. Mean over the 2N anchors."""
    z = torch.nn.functional.normalize(torch.cat([first, second]), dim=-1)
    n = first.shape[0]
    similarity = z @ z.T / temperature
    similarity.fill_diagonal_(float("-inf"))  # an anchor is not its own candidate
    targets = torch.cat([torch.arange(n, 2 * n), torch.arange(0, n)])
    return torch.nn.functional.cross_entropy(similarity, targets)


def pretrain_contrastive(pairs: torch.Tensor, settings: EncoderConfig = EncoderConfig(), *,
                         progress: Callable[[int, float], None] | None = None
                         ) -> ResNetEncoder:
    """A ResNet-10 trained from scratch, without labels, to give two views of a moment
    the same features and other moments other ones (SimCLR's objective).

    ``pairs`` is uint8 ``[N, 2, H, W, 3]``: each moment as the task shows it and under
    other colours and lights (``reshil.task_tools.scene_views``); each view is also shifted
    by up to ``SHIFT_PX`` pixels. The features then carry the scene's geometry (poses,
    contacts, edges) and not its appearance. A 2-layer projection head is trained with
    the encoder and dropped. Returns the frozen encoder (BatchNorm's running statistics
    from the pretraining batches).
    """
    if pairs.dtype != torch.uint8 or pairs.dim() != 5 or pairs.shape[1] != 2:
        raise ValueError(f"pairs must be uint8 [N, 2, H, W, 3], got {pairs.dtype} "
                         f"{tuple(pairs.shape)}")
    if pairs.shape[0] < 2:
        raise ValueError(f"contrastive pretraining needs at least 2 moments, got "
                         f"{pairs.shape[0]}")
    torch.manual_seed(settings.seed)
    generator = torch.Generator().manual_seed(settings.seed)
    encoder = ResNetEncoder()
    head = nn.Sequential(nn.Linear(encoder.features, 256), nn.ReLU(), nn.Linear(256, 128))
    parameters = [*encoder.parameters(), *head.parameters()]
    optimizer = torch.optim.AdamW(parameters, lr=settings.lr, weight_decay=1e-4)
    batch = min(settings.batch_size, pairs.shape[0])
    encoder.train()
    for iteration in range(settings.iterations):
        rows = torch.randperm(pairs.shape[0], generator=generator)[:batch]
        views = pairs[rows]  # [B, 2, H, W, 3]
        images = encoder.prepare(views.reshape(-1, *views.shape[2:]))
        images = random_shift(images, SHIFT_PX, generator)
        features = encoder.forward_maps(images).mean(dim=(-2, -1))
        projected = head(features).reshape(batch, 2, -1)
        loss = contrastive_loss(projected[:, 0], projected[:, 1], settings.temperature)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if not torch.isfinite(loss):
            raise RuntimeError(f"encoder pretraining diverged at iteration {iteration} "
                               "(loss not finite); try a lower encoder.lr")
        if progress is not None:
            progress(iteration, float(loss.detach()))
    return encoder.freeze()


# ------------------------------------------------------------------------ state dicts

def _unwrap(payload, path: pathlib.Path) -> dict[str, torch.Tensor]:
    """The tensors of a checkpoint: under ``state_dict``/``model``/``state_dict_ema`` when
    nested (training frameworks' layouts), wrapper prefixes such as ``module.`` removed."""
    for _ in range(3):
        if isinstance(payload, dict) and not any(isinstance(v, torch.Tensor)
                                                 for v in payload.values()):
            nested = [payload[k] for k in ("state_dict", "model", "state_dict_ema", "module")
                      if isinstance(payload.get(k), dict)]
            if not nested:
                break
            payload = nested[0]
    if not isinstance(payload, dict) or not payload or \
            not all(isinstance(v, torch.Tensor) for v in payload.values()):
        raise files.DataFileError(f"{path} holds no state dict of tensors (a torchvision or "
                                  "timm ResNet checkpoint)")
    state = dict(payload)
    for prefix in WRAPPER_PREFIXES:
        if all(key.startswith(prefix) for key in state):
            state = {key[len(prefix):]: value for key, value in state.items()}
    return state


def architecture_of(state: dict[str, torch.Tensor], path: pathlib.Path) -> dict:
    """``ResNetEncoder``'s arguments read off a state dict's names and shapes."""
    if "conv1.weight" in state:
        stem = [int(state["conv1.weight"].shape[0])]
        if tuple(state["conv1.weight"].shape[1:]) != (3, 7, 7):
            raise files.DataFileError(f"{path}: conv1.weight has shape "
                                      f"{tuple(state['conv1.weight'].shape)}, not a 7x7 RGB stem")
    elif {"conv1.0.weight", "conv1.3.weight", "conv1.6.weight"} <= state.keys():
        stem = [int(state[f"conv1.{i}.weight"].shape[0]) for i in (0, 3, 6)]
    else:
        raise files.DataFileError(f"{path}: no ResNet stem (conv1.weight, or a deep stem "
                                  "conv1.0/3/6.weight); is it a torchvision or timm ResNet?")
    if any(re.match(r"layer\d+\.\d+\.conv3\.", key) for key in state):
        raise files.DataFileError(f"{path} is a bottleneck ResNet (ResNet-50 and up); the "
                                  "encoder takes basic-block ResNets (ResNet-10/18/34)")
    blocks, widths = [], []
    for stage in range(1, 9):
        indices = {int(m.group(1)) for key in state
                   if (m := re.match(rf"layer{stage}\.(\d+)\.conv1\.weight$", key))}
        if not indices:
            break
        if indices != set(range(len(indices))):
            raise files.DataFileError(f"{path}: layer{stage} has blocks {sorted(indices)}")
        blocks.append(len(indices))
        widths.append(int(state[f"layer{stage}.0.conv1.weight"].shape[0]))
    if not blocks:
        raise files.DataFileError(f"{path}: no residual stages (layer1.0.conv1.weight, ...)")
    pooled = any(re.match(r"layer\d+\.0\.downsample\.2\.weight$", key) for key in state)
    return {"blocks": tuple(blocks), "widths": tuple(widths), "stem": tuple(stem),
            "pooled_shortcut": pooled}


def from_state_dict(state: dict[str, torch.Tensor], *, path: str | pathlib.Path = "<state>"
                    ) -> ResNetEncoder:
    """A frozen ``ResNetEncoder`` holding ``state`` (torchvision's or timm's names; the
    classifier ``fc.*`` and BatchNorm's ``num_batches_tracked`` are ignored). A missing,
    extra or misshapen tensor is a one-line error naming it."""
    path = pathlib.Path(path)
    state = {key: value for key, value in _unwrap(state, path).items()
             if not key.startswith("fc.") and not key.endswith("num_batches_tracked")}
    encoder = ResNetEncoder(**architecture_of(state, path))
    own = {key: value for key, value in encoder.state_dict().items()
           if not key.endswith("num_batches_tracked")}  # a counter, not a weight
    missing = sorted(own.keys() - state.keys())
    extra = sorted(state.keys() - own.keys())
    if missing or extra:
        raise files.DataFileError(
            f"{path} does not fit a ResNet of blocks {encoder.architecture['blocks']}: "
            + (f"missing {missing[0]}" if missing else f"unexpected {extra[0]}")
            + (f" (and {len(missing) + len(extra) - 1} more)" if len(missing) + len(extra) > 1
               else ""))
    for key, value in state.items():
        if tuple(value.shape) != tuple(own[key].shape):
            raise files.DataFileError(f"{path}: {key} has shape {tuple(value.shape)}, the "
                                      f"architecture it implies needs {tuple(own[key].shape)}")
        if value.is_floating_point() and not torch.isfinite(value).all():
            raise files.DataFileError(f"{path}: {key} holds NaN or inf")
    encoder.load_state_dict({key: value.float() for key, value in state.items()},
                            strict=False)  # strict but for the counters, checked above
    return encoder.freeze()


def read_state_dict(path: str | pathlib.Path) -> dict:
    """The tensors of a ``.pth``/``.pt``/``.bin`` file (``torch.load(weights_only=True)``)
    or a ``.safetensors`` file (the ``safetensors`` package, the ``encoders`` extra)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise files.DataFileError(f"{path}: no such file (encoder weights)")
    if path.suffix != ".safetensors":
        return files.load_weights(path, what="encoder weights")
    try:
        from safetensors import SafetensorError
        from safetensors.torch import load_file
    except ImportError:
        raise ImportError(f"{path} is a safetensors file: pip install 'reshil[encoders]' "
                          "(the safetensors package) to read it") from None
    try:
        return load_file(str(path))
    except (SafetensorError, OSError) as error:
        raise files.DataFileError(f"{path} is not a readable safetensors file "
                                  f"({str(error).splitlines()[0]})") from None


def load_encoder(path: str | pathlib.Path) -> ResNetEncoder:
    """The frozen encoder of a weights file: a torchvision- or timm-layout ResNet state
    dict, or an encoder this project wrote (``save_encoder``)."""
    payload = read_state_dict(path)
    if isinstance(payload, dict) and payload.get("format") == ENCODER_FORMAT:
        return from_state_dict(payload.get("state_dict"), path=path)
    return from_state_dict(payload, path=path)


def save_encoder(path: str | pathlib.Path, encoder: ResNetEncoder, **facts) -> pathlib.Path:
    """Writes ``encoder`` atomically, with ``facts`` (plain values: how it was made)."""
    return files.atomic_torch_save({"format": ENCODER_FORMAT, **facts,
                                    "architecture": encoder.architecture,
                                    "fingerprint": encoder.fingerprint(),
                                    "state_dict": encoder.state_dict()}, path)


__all__ = ["ENCODER_FORMAT", "IMAGENET_MEAN", "IMAGENET_STD", "BasicBlock", "EncodeImages",
           "ResNetEncoder", "feature_key",
           "architecture_of", "contrastive_loss", "from_state_dict", "load_encoder",
           "pretrain_contrastive", "random_shift", "read_state_dict", "save_encoder"]
