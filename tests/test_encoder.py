"""The frozen visual encoder: loading torchvision's and timm's ResNet layouts, refusing
what is not one, the image transform, and the default encoder's pretraining and cache.

torchvision and timm cannot be installed beside this project's torch on the machines it
is tested on (their wheels pin other torch builds), so the reference modules below
rebuild the two libraries' ResNet module trees as those libraries name them:
torchvision's ``ResNet`` with ``BasicBlock`` (7x7 stem, strided 1x1 shortcuts) and timm's
``resnet10t`` (a deep tiered 3x3 stem of 24, 32 and 64 channels, average-pooled
shortcuts). Their state dicts are the files a user would bring.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from torch import nn

from reshil import files
from reshil.encoder import (IMAGENET_MEAN, IMAGENET_STD, EncodeImages, ResNetEncoder,
                            contrastive_loss, feature_key, load_encoder, pretrain_contrastive,
                            random_shift, save_encoder)
from reshil.settings import EncoderConfig


class TorchvisionBlock(nn.Module):
    def __init__(self, inplanes, planes, stride):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = (nn.Sequential(nn.Conv2d(inplanes, planes, 1, stride, bias=False),
                                         nn.BatchNorm2d(planes))
                           if stride != 1 or inplanes != planes else None)

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(out)) + identity)


class TorchvisionResNet(nn.Module):
    """torchvision.models.ResNet(BasicBlock, layers)'s module tree."""

    def __init__(self, layers):
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        inplanes = 64
        for index, (count, planes) in enumerate(zip(layers, (64, 128, 256, 512))):
            blocks = []
            for block in range(count):
                blocks.append(TorchvisionBlock(inplanes, planes,
                                               2 if index and not block else 1))
                inplanes = planes
            setattr(self, f"layer{index + 1}", nn.Sequential(*blocks))
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(512, 1000)

    def features(self, x):
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return torch.flatten(self.avgpool(x), 1)


class TimmBlock(nn.Module):
    def __init__(self, inplanes, planes, stride):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.act1 = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.act2 = nn.ReLU(inplace=True)
        self.downsample = None
        if stride != 1 or inplanes != planes:
            pool = (nn.AvgPool2d(2, stride, ceil_mode=True, count_include_pad=False)
                    if stride != 1 else nn.Identity())
            self.downsample = nn.Sequential(pool, nn.Conv2d(inplanes, planes, 1, bias=False),
                                            nn.BatchNorm2d(planes))

    def forward(self, x):
        shortcut = x if self.downsample is None else self.downsample(x)
        x = self.act1(self.bn1(self.conv1(x)))
        return self.act2(self.bn2(self.conv2(x)) + shortcut)


class TimmResNet10t(nn.Module):
    """timm's resnet10t (stem_type='deep_tiered', stem_width=32, avg_down=True)."""

    def __init__(self):
        super().__init__()
        self.conv1 = nn.Sequential(
            nn.Conv2d(3, 24, 3, 2, 1, bias=False), nn.BatchNorm2d(24), nn.ReLU(inplace=True),
            nn.Conv2d(24, 32, 3, 1, 1, bias=False), nn.BatchNorm2d(32), nn.ReLU(inplace=True),
            nn.Conv2d(32, 64, 3, 1, 1, bias=False))
        self.bn1 = nn.BatchNorm2d(64)
        self.act1 = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        inplanes = 64
        for index, planes in enumerate((64, 128, 256, 512)):
            setattr(self, f"layer{index + 1}",
                    nn.Sequential(TimmBlock(inplanes, planes, 2 if index else 1)))
            inplanes = planes
        self.global_pool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(512, 1000)

    def features(self, x):
        x = self.maxpool(self.act1(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return torch.flatten(self.global_pool(x), 1)


def trained_looking(module: nn.Module, seed: int = 0) -> nn.Module:
    """Random weights and BatchNorm statistics, as a trained checkpoint has (fresh ones
    would hide a norm layer read from the wrong place)."""
    generator = torch.Generator().manual_seed(seed)
    for sub in module.modules():
        if isinstance(sub, nn.BatchNorm2d):
            size = sub.num_features
            sub.running_mean.copy_(torch.randn(size, generator=generator) * 0.1)
            sub.running_var.copy_(torch.rand(size, generator=generator) + 0.5)
            sub.weight.data.copy_(torch.rand(size, generator=generator) + 0.5)
            sub.bias.data.copy_(torch.randn(size, generator=generator) * 0.1)
    return module.eval()


def images(n: int = 3, size: int = 48, seed: int = 1) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (n, size, size, 3), dtype=torch.uint8, generator=generator)


def reference_features(module, batch: torch.Tensor) -> torch.Tensor:
    x = batch.permute(0, 3, 1, 2).float() / 255
    x = (x - torch.tensor(IMAGENET_MEAN).reshape(3, 1, 1)) / torch.tensor(IMAGENET_STD).reshape(3, 1, 1)
    with torch.no_grad():
        return module.features(x)


@pytest.mark.parametrize("make, layout", [
    (lambda: TorchvisionResNet((1, 1, 1, 1)), "torchvision ResNet-10"),
    (lambda: TorchvisionResNet((2, 2, 2, 2)), "torchvision ResNet-18"),
    (TimmResNet10t, "timm resnet10t"),
])
def test_a_torchvision_or_timm_state_dict_gives_its_modules_features(tmp_path, make, layout):
    torch.manual_seed(0)
    source = trained_looking(make())
    path = tmp_path / "weights.pth"
    torch.save(source.state_dict(), path)
    encoder = load_encoder(path)
    batch = images()
    torch.testing.assert_close(encoder(batch), reference_features(source, batch),
                               rtol=1e-5, atol=1e-5)
    assert encoder(batch).shape == (3, 512)


def test_a_training_checkpoint_with_a_wrapper_prefix_loads(tmp_path):
    torch.manual_seed(0)
    source = trained_looking(TimmResNet10t())
    path = tmp_path / "checkpoint.pth.tar"
    torch.save({"epoch": 90, "state_dict": {f"module.{k}": v
                                            for k, v in source.state_dict().items()}}, path)
    batch = images()
    torch.testing.assert_close(load_encoder(path)(batch), reference_features(source, batch),
                               rtol=1e-5, atol=1e-5)


def test_a_safetensors_file_loads(tmp_path):
    safetensors = pytest.importorskip("safetensors.torch")
    torch.manual_seed(0)
    source = trained_looking(TorchvisionResNet((1, 1, 1, 1)))
    path = tmp_path / "model.safetensors"
    safetensors.save_file({k: v.contiguous() for k, v in source.state_dict().items()}, path)
    batch = images()
    torch.testing.assert_close(load_encoder(path)(batch), reference_features(source, batch),
                               rtol=1e-5, atol=1e-5)


def _state(**changes):
    state = trained_looking(TorchvisionResNet((1, 1, 1, 1))).state_dict()
    for key, value in changes.items():
        if value is None:
            del state[key.replace("__", ".")]
        else:
            state[key.replace("__", ".")] = value
    return state


class Payload:
    def __reduce__(self):
        return (print, ("ran",))


@pytest.mark.parametrize("write, message", [
    (lambda p: p.write_bytes(b"PK\x03\x04 not a zip"), "not a readable encoder weights"),
    (lambda p: torch.save({"state_dict": Payload()}, p), "could run code"),
    (lambda p: torch.save(_state(layer1__0__bn2__weight=None), p), "missing layer1.0.bn2.weight"),
    (lambda p: torch.save(_state(layer2__0__conv1__weight=torch.zeros(128, 64, 5, 5)), p),
     "layer2.0.conv1.weight has shape"),
    (lambda p: torch.save({**_state(), "layer1.0.conv3.weight": torch.zeros(64, 64, 1, 1)}, p),
     "bottleneck"),
    (lambda p: torch.save({"head.weight": torch.zeros(3, 3)}, p), "no ResNet stem"),
    (lambda p: torch.save({"epoch": 3}, p), "no state dict of tensors"),
    (lambda p: torch.save(_state(bn1__weight=torch.full((64,), float("nan"))), p),
     "bn1.weight holds NaN"),
])
def test_a_bad_weights_file_is_a_one_line_error(tmp_path, write, message):
    path = tmp_path / "weights.pth"
    write(path)
    with pytest.raises(files.DataFileError, match=message) as error:
        load_encoder(path)
    assert "\n" not in str(error.value)


def test_a_missing_file_is_named(tmp_path):
    with pytest.raises(files.DataFileError, match="no such file"):
        load_encoder(tmp_path / "nothing.pth")


def test_the_encoder_stays_frozen_and_its_fingerprint_names_its_weights(tmp_path):
    torch.manual_seed(0)
    encoder = ResNetEncoder().freeze()
    parent = nn.Sequential(encoder)
    parent.train()
    assert not encoder.training and not any(p.requires_grad for p in encoder.parameters())
    path = save_encoder(tmp_path / "encoder.pt", encoder)
    again = load_encoder(path)
    assert again.fingerprint() == encoder.fingerprint()
    batch = images()
    assert torch.equal(again(batch), encoder(batch))
    with torch.no_grad():
        again.layer4[0].bn2.running_mean[0] += 1e-3
    assert again.fingerprint() != encoder.fingerprint()


def test_a_frozen_encoder_computes_in_channels_last_with_the_same_features():
    """``freeze`` lays the weights out channels-last for speed; the features stay those of
    the plain layout (equal here to the bit; rounding may differ on other CPUs)."""
    torch.manual_seed(0)
    plain = trained_looking(ResNetEncoder()).eval()
    frozen = copy.deepcopy(plain).freeze()
    assert frozen.conv1.weight.is_contiguous(memory_format=torch.channels_last)
    assert not plain.conv1.weight.is_contiguous(memory_format=torch.channels_last)
    assert frozen.fingerprint() == plain.fingerprint()  # the same weights, laid out otherwise
    batch = images()
    with torch.no_grad():
        torch.testing.assert_close(frozen(batch), plain(batch), rtol=1e-6, atol=1e-6)


def test_the_encoder_refuses_what_is_not_an_image_batch():
    with pytest.raises(ValueError, match="uint8 images"):
        ResNetEncoder()(torch.zeros(2, 32, 32, 3))


def test_encode_images_replaces_each_camera_by_its_features():
    from tensordict import TensorDict
    from torchrl.data import Composite, Unbounded

    torch.manual_seed(0)
    encoder = ResNetEncoder().freeze()
    transform = EncodeImages(encoder, ["left", "right"])
    batch = images(4, 32).reshape(2, 2, 32, 32, 3)
    data = TensorDict({"left": batch[:, 0], "right": batch[:, 1]}, batch_size=[2])
    out = transform._call(data.clone())
    assert set(out.keys()) == {feature_key("left"), feature_key("right")}
    torch.testing.assert_close(out[feature_key("right")], encoder(batch[:, 1]))
    spec = transform.transform_observation_spec(Composite(
        left=Unbounded(shape=(32, 32, 3), dtype=torch.uint8),
        right=Unbounded(shape=(32, 32, 3), dtype=torch.uint8)))
    assert set(spec.keys()) == {"left_features", "right_features"}
    assert spec["left_features"].shape == (512,)


def test_the_contrastive_loss_is_low_when_views_agree_and_high_when_they_do_not():
    first = torch.eye(4) * 10
    # each anchor's positive is its own other view: the loss is the log of the
    # partition over 7 candidates, with exact values for orthogonal unit rows
    matched = contrastive_loss(first, first.clone(), temperature=1.0)
    expected = -np.log(np.e / (np.e + 6 * np.exp(0.0)))
    assert matched.item() == pytest.approx(expected, rel=1e-6)
    swapped = contrastive_loss(first, first.roll(1, dims=0), temperature=1.0)
    assert swapped.item() > matched.item()


def test_random_shift_moves_by_at_most_the_pad():
    generator = torch.Generator().manual_seed(0)
    image = torch.zeros(1, 1, 9, 9)
    image[0, 0, 4, 4] = 1.0
    for _ in range(20):
        shifted = random_shift(image, 2, generator)
        row, col = divmod(int(shifted.reshape(-1).argmax()), 9)
        assert abs(row - 4) <= 2 and abs(col - 4) <= 2 and shifted.sum() == 1.0


def test_contrastive_pretraining_is_seeded_and_learns():
    generator = torch.Generator().manual_seed(0)
    pairs = torch.randint(0, 256, (8, 1, 24, 24, 3), dtype=torch.uint8,
                          generator=generator).expand(8, 2, 24, 24, 3).contiguous()
    settings = EncoderConfig(iterations=6, batch_size=8, lr=1e-3)
    losses = []
    first = pretrain_contrastive(pairs, settings, progress=lambda i, loss: losses.append(loss))
    second = pretrain_contrastive(pairs, settings)
    assert first.fingerprint() == second.fingerprint()
    assert losses[-1] < losses[0]
    assert not first.training
