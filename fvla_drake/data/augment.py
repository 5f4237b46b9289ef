"""Image augmentations of shared/reference/anchors.md (openpi's), seeded and torch-only.

Non-wrist views: a random crop of 95 % of each side resized back to the full size, and a
rotation of U(-5, 5) degrees about the image centre, done together as one bilinear resampling
(`grid_sample`, zeros outside the source). All views: colour jitter with torchvision's
semantics, in the fixed order brightness, contrast, saturation: brightness factor
U(1 - 0.3, 1 + 0.3) multiplies the image; contrast factor U(0.6, 1.4) blends with the mean of
the image's grey level; saturation factor U(0.5, 1.5) blends with the per-pixel grey level;
values clamped to [0, 1] after each step.

Works on one sample ([3, H, W]) or a batch ([B, 3, H, W]) on any device; every image of a batch
gets its own draws. uint8 in gives uint8 out (rounded), float in [0, 1] gives float out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from fvla_drake.config import CAMERA_NAMES

_GREY = (0.299, 0.587, 0.114)
"""ITU-R 601 luma weights, as torchvision's rgb_to_grayscale."""


@dataclass
class ImageAugmentation:
    """The training-time augmentation; `aug(sample, generator=g)` returns a new sample dict.

    Applies to the keys `observation.images.<camera>`; cameras named in `wrist_cameras` get
    colour jitter only.
    """

    crop_fraction: float = 0.95
    """Side of the random crop relative to the image side (anchors.md: 95 %)."""
    max_rotation_deg: float = 5.0
    """Rotation drawn from U(-max, max), degrees (anchors.md: +-5 deg)."""
    brightness: float = 0.3
    contrast: float = 0.4
    saturation: float = 0.5
    """Colour jitter strengths, torchvision's meaning (anchors.md: 0.3, 0.4, 0.5)."""
    cameras: tuple[str, ...] = CAMERA_NAMES
    wrist_cameras: tuple[str, ...] = ("wrist",)
    seed: int = 0
    """Seed of the internal generator used when a call passes no generator."""

    def __post_init__(self) -> None:
        self._generator = torch.Generator().manual_seed(self.seed)

    def __call__(self, sample: dict, generator: torch.Generator | None = None) -> dict:
        g = generator if generator is not None else self._generator
        out = dict(sample)
        for cam in self.cameras:
            key = f"observation.images.{cam}"
            if key in sample:
                out[key] = augment_images(
                    sample[key], g, geometric=cam not in self.wrist_cameras,
                    crop_fraction=self.crop_fraction, max_rotation_deg=self.max_rotation_deg,
                    brightness=self.brightness, contrast=self.contrast,
                    saturation=self.saturation,
                )
        return out


def _grey(x: torch.Tensor) -> torch.Tensor:
    w = torch.tensor(_GREY, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    return (x * w).sum(dim=1, keepdim=True)


def augment_images(
    images: torch.Tensor,
    generator: torch.Generator,
    *,
    geometric: bool = True,
    crop_fraction: float = 0.95,
    max_rotation_deg: float = 5.0,
    brightness: float = 0.3,
    contrast: float = 0.4,
    saturation: float = 0.5,
) -> torch.Tensor:
    """Augment [3, H, W] or [B, 3, H, W] images (uint8 or float in [0, 1]).

    Args:
        images: the images; returned with the same shape, dtype and device.
        generator: CPU torch.Generator the random parameters are drawn from.
        geometric: apply the crop + resize + rotation (False for wrist views).
        crop_fraction, max_rotation_deg, brightness, contrast, saturation: see ImageAugmentation.
    """
    single = images.dim() == 3
    x = images[None] if single else images
    if x.dim() != 4 or x.shape[1] != 3:
        raise ValueError(f"augment_images: expected [3, H, W] or [B, 3, H, W], got {list(images.shape)}")
    is_uint8 = x.dtype == torch.uint8
    x = x.float() / 255.0 if is_uint8 else x.float()
    B, _, H, W = x.shape
    dev = x.device

    def draw(lo: float, hi: float) -> torch.Tensor:
        return (lo + (hi - lo) * torch.rand(B, generator=generator)).to(dev)

    if geometric:
        s = crop_fraction
        theta = draw(-max_rotation_deg, max_rotation_deg) * (math.pi / 180.0)
        # crop centre offset, pixels, so that the crop stays inside the image
        cx = draw(-(1 - s) * W / 2, (1 - s) * W / 2)
        cy = draw(-(1 - s) * H / 2, (1 - s) * H / 2)
        cos, sin = torch.cos(theta), torch.sin(theta)
        # output normalised (u, v) -> input normalised, via pixel units about the centre
        mat = torch.stack([
            torch.stack([s * cos, -s * sin * (H / W), 2 * cx / W], dim=-1),
            torch.stack([s * sin * (W / H), s * cos, 2 * cy / H], dim=-1),
        ], dim=1)
        grid = F.affine_grid(mat, [B, 3, H, W], align_corners=False)
        x = F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)

    b = draw(max(0.0, 1 - brightness), 1 + brightness).view(B, 1, 1, 1)
    x = (x * b).clamp(0.0, 1.0)
    c = draw(max(0.0, 1 - contrast), 1 + contrast).view(B, 1, 1, 1)
    mean = _grey(x).mean(dim=(1, 2, 3), keepdim=True)
    x = (c * x + (1 - c) * mean).clamp(0.0, 1.0)
    sat = draw(max(0.0, 1 - saturation), 1 + saturation).view(B, 1, 1, 1)
    x = (sat * x + (1 - sat) * _grey(x)).clamp(0.0, 1.0)

    if is_uint8:
        x = (x * 255.0).round().to(torch.uint8)
    else:
        x = x.to(images.dtype)
    return x[0] if single else x
