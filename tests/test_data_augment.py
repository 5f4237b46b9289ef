"""Image augmentations (anchors.md): seeded, shape/dtype preserving, wrist views not warped."""

from __future__ import annotations

import math

import pytest
import torch

from fvla_drake.data.augment import ImageAugmentation, augment_images


def _images(b: int = 2, h: int = 32, w: int = 32) -> torch.Tensor:
    yy, xx = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    img = torch.stack([xx * 255 // w, yy * 255 // h, (xx + yy) * 127 // (h + w)]).to(torch.uint8)
    return img.expand(b, 3, h, w).clone()


def _sample() -> dict:
    imgs = _images(1)[0]
    return {f"observation.images.{c}": imgs.clone() for c in ("left", "right", "wrist")} | {
        "observation.state": torch.zeros(8)}


def test_same_seed_same_output_and_dtype_kept():
    s = _sample()
    a = ImageAugmentation()(s, generator=torch.Generator().manual_seed(7))
    b = ImageAugmentation()(s, generator=torch.Generator().manual_seed(7))
    c = ImageAugmentation()(s, generator=torch.Generator().manual_seed(8))
    for k in ("observation.images.left", "observation.images.wrist"):
        assert a[k].dtype == torch.uint8 and a[k].shape == s[k].shape
        assert torch.equal(a[k], b[k])
        assert not torch.equal(a[k], c[k])
    assert torch.equal(a["observation.state"], s["observation.state"])
    # the internal generator is seeded too
    assert torch.equal(ImageAugmentation(seed=1)(s)["observation.images.left"],
                       ImageAugmentation(seed=1)(s)["observation.images.left"])


def test_wrist_gets_colour_jitter_only():
    s = _sample()
    no_colour = ImageAugmentation(brightness=0.0, contrast=0.0, saturation=0.0)
    out = no_colour(s, generator=torch.Generator().manual_seed(0))
    assert torch.equal(out["observation.images.wrist"], s["observation.images.wrist"])
    assert not torch.equal(out["observation.images.left"], s["observation.images.left"])


def test_identity_parameters_are_identity():
    x = _images(3)
    y = augment_images(x, torch.Generator().manual_seed(0), crop_fraction=1.0, max_rotation_deg=0.0,
                       brightness=0.0, contrast=0.0, saturation=0.0)
    assert torch.equal(x, y)


def test_crop_rotation_bounds():
    """A bright centre dot moves by at most the crop offset plus the rotation about the centre."""
    h = w = 64
    x = torch.zeros(64, 3, h, w)
    x[:, :, 31:33, 31:33] = 1.0
    y = augment_images(x, torch.Generator().manual_seed(1), brightness=0, contrast=0, saturation=0)
    assert y.dtype == torch.float32 and y.shape == x.shape
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32),
                            indexing="ij")
    m = y[:, 0]
    cy = (m * ys).sum((1, 2)) / m.sum((1, 2))
    cx = (m * xs).sum((1, 2)) / m.sum((1, 2))
    # crop offset <= (1 - 0.95) * 64 / 2 = 1.6 px in the source, scaled by 1 / 0.95 in the output
    limit = 1.6 / 0.95 + 1.0
    assert float((cx - 31.5).abs().max()) <= limit and float((cy - 31.5).abs().max()) <= limit
    assert float((cx - 31.5).abs().max()) > 0.2  # it does move


def test_colour_jitter_ranges():
    x = torch.full((256, 3, 4, 4), 0.5)
    y = augment_images(x, torch.Generator().manual_seed(2), geometric=False, contrast=0, saturation=0)
    ratio = y[:, 0, 0, 0] / 0.5
    assert 0.7 - 1e-6 <= float(ratio.min()) and float(ratio.max()) <= 1.3 + 1e-6
    assert float(ratio.max() - ratio.min()) > 0.4  # spans most of U(0.7, 1.3)


def test_rejects_bad_shape():
    with pytest.raises(ValueError, match=r"\[3, H, W\]"):
        augment_images(torch.zeros(4, 4), torch.Generator())


def test_batch_draws_differ_per_image():
    x = _images(4)
    y = augment_images(x, torch.Generator().manual_seed(3))
    assert not torch.equal(y[0], y[1])
    assert math.isfinite(float(y.float().mean()))


def test_a_batch_is_augmented_as_its_samples_one_by_one():
    aug = ImageAugmentation()
    g = torch.Generator().manual_seed(4)
    samples = [{f"observation.images.{c}": torch.randint(0, 256, (3, 24, 32), generator=g, dtype=torch.uint8)
                for c in ("left", "right", "wrist")} | {"task": "t"} for _ in range(6)]
    one_by_one = [aug(s, generator=torch.Generator().manual_seed(i)) for i, s in enumerate(samples)]
    batched = aug.batch(samples, [torch.Generator().manual_seed(i) for i in range(6)])
    for a, b in zip(one_by_one, batched):
        for k in ("left", "right", "wrist"):
            assert torch.equal(a[f"observation.images.{k}"], b[f"observation.images.{k}"])
        assert b["task"] == "t"
    # a sample without one camera, or of another size, takes the one-by-one path: same answer
    mixed = [dict(samples[0]), {k: v for k, v in samples[1].items() if "right" not in k}, samples[2]]
    mixed[2] = {**samples[2], "observation.images.left": torch.zeros(3, 16, 16, dtype=torch.uint8)}
    ref = [aug(s, generator=torch.Generator().manual_seed(10 + i)) for i, s in enumerate(mixed)]
    got = aug.batch(mixed, [torch.Generator().manual_seed(10 + i) for i in range(3)])
    for a, b in zip(ref, got):
        assert a.keys() == b.keys()
        for k in a:
            if k.startswith("observation.images."):
                assert torch.equal(a[k], b[k])
    with pytest.raises(ValueError, match="generators"):
        aug.batch(samples, [g])


# ----------------------------------------------------------------------------- the state shift
def _training_sample(seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    state = torch.cat([torch.rand(3, generator=g), torch.tensor([1.0, 0.0, 0.0, 0.0]), torch.tensor([0.05])])
    return {"observation.state": state.float(), "action": torch.randn(30, 14, generator=g),
            "observation.images.left": torch.randint(0, 256, (3, 16, 16), dtype=torch.uint8, generator=g),
            "task": "assemble the gears"}


def test_state_shift_moves_the_position_and_keeps_every_absolute_target():
    from fvla_drake.data.augment import StateShift
    shift = StateShift(0.02)
    shifts = []
    for seed in range(200):
        s = _training_sample(seed)
        kept = {k: s[k].clone() for k in ("observation.state", "action")}
        out = shift(s, generator=torch.Generator().manual_seed(seed))
        assert all(torch.equal(s[k], v) for k, v in kept.items())                 # the input untouched
        delta = out["observation.state"][:3] - s["observation.state"][:3]
        shifts.append(delta)
        assert float(delta[2]) == 0.0 and float(delta[:2].norm()) <= 0.02 + 1e-6
        # p_WE + dp is where the chunk goes: unchanged to float32 rounding
        before = s["observation.state"][:3] + s["action"][:, :3]
        after = out["observation.state"][:3] + out["action"][:, :3]
        assert torch.allclose(before, after, atol=1e-6)
        assert torch.equal(out["observation.state"][3:], s["observation.state"][3:])
        assert torch.equal(out["action"][:, 3:], s["action"][:, 3:])
        assert out["observation.images.left"] is s["observation.images.left"] and out["task"] == s["task"]
        assert not torch.equal(out["observation.state"], s["observation.state"])
    r = torch.stack(shifts)[:, :2].norm(dim=1)
    assert float(r.max()) > 0.018 and float(r.min()) < 0.005      # the whole disc is drawn
    assert float((r < 0.02 / math.sqrt(2)).float().mean()) == pytest.approx(0.5, abs=0.1)   # uniform in area
    # the same generator gives the same bytes, and batch = one by one
    a = shift(_training_sample(3), generator=torch.Generator().manual_seed(9))
    b = shift.batch([_training_sample(3)], [torch.Generator().manual_seed(9)])[0]
    assert torch.equal(a["observation.state"], b["observation.state"]) and torch.equal(a["action"], b["action"])


def test_state_shift_refuses_a_radius_that_is_not_a_positive_distance_and_a_sample_without_state():
    from fvla_drake.data.augment import StateShift
    for bad in (0.0, -0.01, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="max_shift_m must be a positive distance"):
            StateShift(bad)
    with pytest.raises(KeyError, match="observation.state"):
        StateShift(0.01)({"action": torch.zeros(30, 14)}, generator=torch.Generator())


def test_a_transform_added_after_the_image_augmentation_leaves_its_draws_as_they_were():
    from fvla_drake.data.augment import StateShift, Transforms
    samples = [_training_sample(i) for i in range(4)]
    alone = ImageAugmentation(cameras=("left",)).batch(samples, [torch.Generator().manual_seed(i) for i in range(4)])
    both = Transforms((ImageAugmentation(cameras=("left",)), StateShift(0.02))).batch(
        samples, [torch.Generator().manual_seed(i) for i in range(4)])
    one_by_one = [Transforms((ImageAugmentation(cameras=("left",)), StateShift(0.02)))(s, torch.Generator().manual_seed(i))
                  for i, s in enumerate(samples)]
    for x, y, z in zip(alone, both, one_by_one):
        assert torch.equal(x["observation.images.left"], y["observation.images.left"])
        assert torch.equal(y["observation.state"], z["observation.state"]) and torch.equal(y["action"], z["action"])
        assert not torch.equal(y["observation.state"], x["observation.state"])
