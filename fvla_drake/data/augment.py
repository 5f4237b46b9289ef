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
        return self.batch([sample], [g])[0]

    def _draw(self, image: torch.Tensor, cam: str, g: torch.Generator) -> dict[str, torch.Tensor]:
        n = 1 if image.dim() == 3 else image.shape[0]
        return draw_parameters(g, n, tuple(image.shape[-2:]), geometric=cam not in self.wrist_cameras,
                               crop_fraction=self.crop_fraction, max_rotation_deg=self.max_rotation_deg,
                               brightness=self.brightness, contrast=self.contrast, saturation=self.saturation)

    def _draw_batch(self, samples: list[dict], generators: list[torch.Generator]) -> dict | None:
        """{camera: {parameter: [N]}}: the draws of `_draw` for every sample, when every sample
        holds the same cameras as [3, H, W] images of one size: one `torch.rand` call per sample
        (a CPU generator's n draws at once are its n draws one by one), the arithmetic once per
        parameter over the batch. None when the samples do not fit that pattern."""
        keys = [(cam, f"observation.images.{cam}") for cam in self.cameras if f"observation.images.{cam}" in samples[0]]
        first = samples[0]
        if not keys or any(any(k not in s or s[k].dim() != 3 or s[k].shape != first[k].shape
                               or s[k].dtype != first[k].dtype for _, k in keys)
                           or sum(k.startswith("observation.images.") and k.removeprefix("observation.images.")
                                  in self.cameras for k in s) != len(keys) for s in samples):
            return None
        layout = [(cam, parameter_ranges(tuple(first[key].shape[-2:]), geometric=cam not in self.wrist_cameras,
                                         crop_fraction=self.crop_fraction, max_rotation_deg=self.max_rotation_deg,
                                         brightness=self.brightness, contrast=self.contrast,
                                         saturation=self.saturation)) for cam, key in keys]
        columns = sum(len(r) for _, r in layout)
        u = torch.stack([torch.rand(columns, generator=g) for g in generators])        # [N, columns]
        drawn: dict[str, dict[str, torch.Tensor]] = {}
        c = 0
        for cam, ranges in layout:
            drawn[cam] = {}
            for name, lo, hi in ranges:
                drawn[cam][name] = _from_uniform(u[:, c], lo, hi, name)
                c += 1
        return drawn

    def batch(self, samples: list[dict], generators: list[torch.Generator]) -> list[dict]:
        """`[self(s, generator=g) for s, g in zip(samples, generators)]`, the same bytes, with the
        image operations run once per camera on the stacked images (several times faster for a
        training batch than sample by sample). Samples of other cameras, sizes or ranks are
        augmented one by one."""
        if len(samples) != len(generators):
            raise ValueError(f"ImageAugmentation.batch: {len(samples)} samples but {len(generators)} generators")
        if not samples:
            return []
        outs = [dict(s) for s in samples]
        drawn = self._draw_batch(samples, generators)
        if drawn is not None:
            for cam, params in drawn.items():
                key = f"observation.images.{cam}"
                y = apply_parameters(torch.stack([s[key] for s in samples]), params, self.crop_fraction)
                for i, out in enumerate(outs):
                    out[key] = y[i]
            return outs
        for s, g, out in zip(samples, generators, outs):      # the draws camera by camera, as they come
            for cam in self.cameras:
                key = f"observation.images.{cam}"
                if key in s:
                    im = s[key]
                    y = apply_parameters(im[None] if im.dim() == 3 else im, self._draw(im, cam, g), self.crop_fraction)
                    out[key] = y[0] if im.dim() == 3 else y
        return outs


def _grey(x: torch.Tensor) -> torch.Tensor:
    w = torch.tensor(_GREY, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    return (x * w).sum(dim=1, keepdim=True)


def parameter_ranges(size: tuple[int, int], *, geometric: bool = True, crop_fraction: float = 0.95,
                     max_rotation_deg: float = 5.0, brightness: float = 0.3, contrast: float = 0.4,
                     saturation: float = 0.5) -> list[tuple[str, float, float]]:
    """(name, low, high) of each random parameter of `augment_images`, in the order drawn:
    rotation (deg), crop centre offset x, y (pixels, so that the crop stays inside the image;
    `size` = (H, W)); brightness, contrast, saturation factors."""
    H, W = size
    s = crop_fraction
    ranges = []
    if geometric:
        ranges += [("theta", -max_rotation_deg, max_rotation_deg),
                   ("cx", -(1 - s) * W / 2, (1 - s) * W / 2), ("cy", -(1 - s) * H / 2, (1 - s) * H / 2)]
    return ranges + [("brightness", max(0.0, 1 - brightness), 1 + brightness),
                     ("contrast", max(0.0, 1 - contrast), 1 + contrast),
                     ("saturation", max(0.0, 1 - saturation), 1 + saturation)]


def _from_uniform(u: torch.Tensor, lo: float, hi: float, name: str) -> torch.Tensor:
    v = lo + (hi - lo) * u
    return v * (math.pi / 180.0) if name == "theta" else v


def draw_parameters(
    generator: torch.Generator,
    batch: int,
    size: tuple[int, int],
    *,
    geometric: bool = True,
    crop_fraction: float = 0.95,
    max_rotation_deg: float = 5.0,
    brightness: float = 0.3,
    contrast: float = 0.4,
    saturation: float = 0.5,
) -> dict[str, torch.Tensor]:
    """The random parameters of `augment_images` for `batch` images, [batch] each, drawn from
    `generator` parameter by parameter in the order of `parameter_ranges` (theta in radians)."""
    ranges = parameter_ranges(size, geometric=geometric, crop_fraction=crop_fraction, max_rotation_deg=max_rotation_deg,
                              brightness=brightness, contrast=contrast, saturation=saturation)
    return {name: _from_uniform(torch.rand(batch, generator=generator), lo, hi, name) for name, lo, hi in ranges}


def apply_parameters(images: torch.Tensor, params: dict[str, torch.Tensor], crop_fraction: float = 0.95) -> torch.Tensor:
    """Augment [B, 3, H, W] images (uint8 or float in [0, 1]) with drawn `params` ([B] each, from
    `draw_parameters`; the geometric step runs when they hold "theta"). Every image is
    processed on its own, so a batch gives the bytes of its images augmented one by one."""
    x = images
    if x.dim() != 4 or x.shape[1] != 3:
        raise ValueError(f"augment_images: expected [3, H, W] or [B, 3, H, W], got {list(images.shape)}")
    is_uint8 = x.dtype == torch.uint8
    x = x.float() / 255.0 if is_uint8 else x.float()
    B, _, H, W = x.shape
    dev = x.device
    p = {k: v.to(dev) for k, v in params.items()}
    if "theta" in p:
        s = crop_fraction
        cos, sin = torch.cos(p["theta"]), torch.sin(p["theta"])
        cx, cy = p["cx"], p["cy"]
        # output normalised (u, v) -> input normalised, via pixel units about the centre
        mat = torch.stack([
            torch.stack([s * cos, -s * sin * (H / W), 2 * cx / W], dim=-1),
            torch.stack([s * sin * (W / H), s * cos, 2 * cy / H], dim=-1),
        ], dim=1)
        grid = F.affine_grid(mat, [B, 3, H, W], align_corners=False)
        x = F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    x = (x * p["brightness"].view(B, 1, 1, 1)).clamp(0.0, 1.0)
    c = p["contrast"].view(B, 1, 1, 1)
    mean = _grey(x).mean(dim=(1, 2, 3), keepdim=True)
    x = (c * x + (1 - c) * mean).clamp(0.0, 1.0)
    sat = p["saturation"].view(B, 1, 1, 1)
    x = (sat * x + (1 - sat) * _grey(x)).clamp(0.0, 1.0)
    if is_uint8:
        return (x * 255.0).round().to(torch.uint8)
    return x.to(images.dtype)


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
    params = draw_parameters(generator, x.shape[0], tuple(x.shape[-2:]), geometric=geometric, crop_fraction=crop_fraction,
                             max_rotation_deg=max_rotation_deg, brightness=brightness, contrast=contrast,
                             saturation=saturation)
    x = apply_parameters(x, params, crop_fraction)
    return x[0] if single else x


STATE_KEY = "observation.state"
ACTION_KEY = "action"


@dataclass
class StateShift:
    """A training-time shift of the proprioceptive position, with the action re-expressed so that
    the chunk's targets stay where they were; `shift(sample, generator=g)` returns a new sample.

    Each sample's TCP position p_WE in ``observation.state`` (its first three entries, m, in W) is
    moved by a horizontal offset drawn uniformly in a disc of radius `max_shift_m`, and the
    position deltas of its ``action`` chunk ([H, 14], `target_pos - p_WE`) by minus that offset:
    the absolute targets p_WE + dp are unchanged, so the state no longer says where over the table
    the targets are, only the images do (the cameras see the arm where it really is). Orientation,
    gripper, forces and every other key are untouched. This is a measured lever against a policy
    that places its grasp where its proprioception leads (`results/v2_main/diagnostics`), not a
    model of sensor error: at inference the state is the measured one. Draws two uniforms per
    sample from the sample's generator, after any transform before it (`Transforms`).
    """

    max_shift_m: float = 0.02

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_shift_m) and self.max_shift_m > 0.0):
            raise ValueError(f"StateShift: max_shift_m must be a positive distance in m, got {self.max_shift_m!r} "
                             "(0 means no shift: leave the transform out)")

    def draw(self, generator: torch.Generator) -> torch.Tensor:
        """[3] the offset (m, in W; z = 0): radius max * sqrt(u), angle 2 pi u', uniform over the disc."""
        u = torch.rand(2, generator=generator, dtype=torch.float64)
        r, a = self.max_shift_m * math.sqrt(float(u[0])), 2.0 * math.pi * float(u[1])
        return torch.tensor([r * math.cos(a), r * math.sin(a), 0.0], dtype=torch.float64)

    def __call__(self, sample: dict, generator: torch.Generator) -> dict:
        for key in (STATE_KEY, ACTION_KEY):
            if key not in sample:
                raise KeyError(f"StateShift needs {key!r} in the sample (a training sample of the data contract)")
        delta = self.draw(generator)
        out = dict(sample)
        state = sample[STATE_KEY].clone()
        state[:3] = (state[:3].double() + delta).to(state.dtype)
        action = sample[ACTION_KEY].clone()
        action[..., :3] = (action[..., :3].double() - delta).to(action.dtype)
        out[STATE_KEY], out[ACTION_KEY] = state, action
        return out

    def batch(self, samples: list[dict], generators: list[torch.Generator]) -> list[dict]:
        if len(samples) != len(generators):
            raise ValueError(f"StateShift.batch: {len(samples)} samples but {len(generators)} generators")
        return [self(s, g) for s, g in zip(samples, generators)]


@dataclass
class Transforms:
    """Several sample transforms in order, each drawing from the sample's generator after the one
    before it (so adding a transform at the end leaves the earlier ones' draws, and bytes, as they
    were); `batch` runs each transform's own `batch` over the whole batch."""

    transforms: tuple

    def __call__(self, sample: dict, generator: torch.Generator) -> dict:
        for t in self.transforms:
            sample = t(sample, generator=generator)
        return sample

    def batch(self, samples: list[dict], generators: list[torch.Generator]) -> list[dict]:
        for t in self.transforms:
            fn = getattr(t, "batch", None)
            samples = fn(samples, generators) if fn is not None else [t(s, generator=g) for s, g in zip(samples, generators)]
        return samples
