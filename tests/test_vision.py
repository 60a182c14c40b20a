"""The policy's image encoder and augmentation (carf_train.vision, issue 29): shapes, the spatial
softmax against an analytic case, the shift against a hand-made crop, gradients, and no augmentation
at evaluation."""

from __future__ import annotations

import torch

from carf_train.vision import ImageEncoder, SpatialSoftmax, VisionObs, random_shift


def test_encoder_shapes_and_uint8_input():
    enc = ImageEncoder(64, features=16, keypoints=8)
    out = enc(torch.randint(0, 256, (5, 3, 64, 64), dtype=torch.uint8))
    assert out.shape == (5, 16) and out.dtype == torch.float32
    assert ImageEncoder(96)(torch.zeros(2, 3, 96, 96, dtype=torch.uint8)).shape == (2, 64)


def test_spatial_softmax_finds_a_peak_where_it_is():
    ss = SpatialSoftmax(5, 7)
    maps = torch.full((1, 2, 5, 7), -1e4)
    maps[0, 0, 0, 6] = 0.0  # top right: x = +1, y = -1
    maps[0, 1, 2, 3] = 0.0  # centre
    xy = ss(maps).view(2, 2)
    torch.testing.assert_close(xy[0], torch.tensor([1.0, -1.0]))
    torch.testing.assert_close(xy[1], torch.tensor([0.0, 0.0]))
    flat = ss(torch.zeros(1, 1, 5, 7))  # a uniform map: the mean position, the centre
    torch.testing.assert_close(flat, torch.zeros(1, 2), atol=1e-6, rtol=0)


def test_random_shift_is_a_crop_of_the_replicate_padded_image():
    img = torch.arange(2 * 3 * 6 * 6, dtype=torch.float32).view(2, 3, 6, 6)
    assert torch.equal(random_shift(img, 0), img)
    g = torch.Generator().manual_seed(7)
    out = random_shift(img, 2, generator=g)
    g = torch.Generator().manual_seed(7)
    ox, oy = torch.randint(0, 5, (2,), generator=g), torch.randint(0, 5, (2,), generator=g)
    padded = torch.nn.functional.pad(img, (2, 2, 2, 2), mode="replicate")
    for i in range(2):
        expect = padded[i, :, oy[i]:oy[i] + 6, ox[i]:ox[i] + 6]
        assert torch.equal(out[i], expect)
    u8 = random_shift(img.to(torch.uint8), 2)
    assert u8.dtype == torch.uint8 and u8.shape == (2, 3, 6, 6)


def test_the_encoder_learns_through_the_keypoints():
    enc = ImageEncoder(32, features=4, keypoints=4)
    x = torch.randint(0, 256, (3, 3, 32, 32), dtype=torch.uint8)
    enc(x).square().sum().backward()
    first = enc.conv[0].weight.grad
    assert first is not None and first.abs().sum() > 0
    assert enc.keypoints.log_temperature.grad is not None


def test_augmentation_acts_in_training_only():
    torch.manual_seed(0)
    obs = VisionObs(("front",), image_size=32, n_obs=2, proprio_dim=3, features=8)
    proprio = torch.randn(4, 6)
    images = {"front": torch.randint(0, 256, (4, 2, 3, 32, 32), dtype=torch.uint8)}
    assert obs.obs_dim == 2 * 3 + 2 * 8
    obs.eval()
    a, b = obs(proprio, images), obs(proprio, images)
    assert a.shape == (4, obs.obs_dim) and torch.equal(a, b)  # evaluation sees the frame as recorded
    torch.testing.assert_close(a[:, :6], proprio)  # proprioception goes through untouched
    obs.train()
    c, d = obs(proprio, images), obs(proprio, images)
    assert not torch.equal(c, d)  # a new shift per call
