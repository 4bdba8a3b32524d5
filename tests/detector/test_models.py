"""R-FCN pieces against hand-computed values, deformable parts at zero offset, losses that fall."""

import pytest
import torch
import torch.nn.functional as F
from torchvision.models.detection.image_list import ImageList
from torchvision.ops import ps_roi_align

from services.detector.models import ModelConfig, build_model
from services.detector.models.rfcn import DeformableConv, deformable_ps_roi_pool

torch.set_num_threads(1)


def _anchors(arch):
    model = build_model(ModelConfig(arch=arch, input_scale=1.0, head_channels=64))
    images = ImageList(torch.zeros(1, 3, 64, 64), [(64, 64)])
    feats = [torch.zeros(1, 8, 4, 4)]          # stride 16
    return model.anchor_generator(images, feats)[0], model.anchor_generator.num_anchors_per_location()[0]


def test_plain_rfcn_has_9_anchors_and_improved_12_from_64_squared():
    plain, n_plain = _anchors("rfcn")
    improved, n_improved = _anchors("rfcn_improved")
    assert (n_plain, n_improved) == (9, 12)
    assert plain.shape == (4 * 4 * 9, 4) and improved.shape == (4 * 4 * 12, 4)

    def areas(a):   # sqrt of the anchor areas, to the nearest 8 px (ratio anchors are rounded to pixels)
        return sorted({int(8 * round(float((b[2] - b[0]) * (b[3] - b[1])) ** 0.5 / 8)) for b in a})

    # at one location: scales 128^2, 256^2, 512^2 (x 3 ratios, same area) vs 64^2 .. 512^2
    assert areas(plain[:9]) == [128, 256, 512]
    assert areas(improved[:12]) == [64, 128, 256, 512]
    # ratios 2:1, 1:1, 1:2 at the 64 scale (torchvision orders ratio-major), centred on cell (0, 0)
    first = improved[[0, 4, 8]]
    wh = sorted((round(float(b[2] - b[0])), round(float(b[3] - b[1]))) for b in first)
    assert wh == [(46, 90), (64, 64), (90, 46)]
    assert torch.allclose((first[:, :2] + first[:, 2:]) / 2, torch.zeros(3, 2), atol=0.6)


def test_ps_roi_pooling_against_a_hand_computed_case():
    # k = 2, one class: 4 score maps, map of bin (i, j) is constant 10*i + j + 1 ...
    k, h, w = 2, 8, 8
    maps = torch.zeros(1, k * k, h, w)
    for i in range(k):
        for j in range(k):
            maps[0, i * k + j] = 10 * i + j + 1
    # ... except a ramp on the bottom-right map, x-coordinate valued
    maps[0, 3] = torch.arange(w, dtype=torch.float32)[None, :].expand(h, w)
    roi = torch.tensor([[0, 0.5, 0.5, 4.5, 4.5]])     # pixel centres 0..4 after the half-pixel shift
    out = ps_roi_align(maps, roi, k, 1.0, sampling_ratio=2)
    assert out.shape == (1, 1, k, k)
    # each bin reads only its own map: top-left 1, top-right 2, bottom-left 11
    assert out[0, 0, 0, 0] == pytest.approx(1.0)
    assert out[0, 0, 0, 1] == pytest.approx(2.0)
    assert out[0, 0, 1, 0] == pytest.approx(11.0)
    # bottom-right bin spans x in [2, 4]; samples at 2.5 and 3.5 of the ramp -> 3.0
    assert out[0, 0, 1, 1] == pytest.approx(3.0)
    # voting: the RoI's score is the mean of its k^2 bins
    assert out.mean((2, 3))[0, 0] == pytest.approx((1 + 2 + 11 + 3) / 4)
    # our deformable pooling with zero offsets computes exactly the same
    zero = deformable_ps_roi_pool(maps, roi, torch.zeros(1, 2, k, k), k, 1.0, 2)
    assert torch.allclose(zero, out, atol=1e-5)


def test_deformable_psroi_with_zero_offsets_equals_plain_and_offsets_move_samples():
    torch.manual_seed(0)
    k, c = 3, 4
    maps = torch.randn(2, k * k * c, 20, 24)
    rois = torch.tensor([[0, 16.0, 16.0, 200.0, 150.0], [1, 40.0, 8.0, 120.0, 100.0], [0, 100.0, 60.0, 300.0, 290.0]])
    plain = ps_roi_align(maps, rois, k, 1 / 16, sampling_ratio=2)
    zero = deformable_ps_roi_pool(maps, rois, torch.zeros(3, 2 * c, k, k), k, 1 / 16, 2)
    assert torch.allclose(zero, plain, atol=1e-5)
    # a shift of one whole RoI width (dx = 10 with gamma 0.1) samples the maps elsewhere
    off = torch.zeros(3, 2 * c, k, k)
    off[:, 0::2] = 10.0
    assert not torch.allclose(deformable_ps_roi_pool(maps, rois, off, k, 1 / 16, 2), plain, atol=1e-3)
    # the offsets receive gradients (they are learned without extra supervision)
    off = torch.zeros(3, 2 * c, k, k, requires_grad=True)
    deformable_ps_roi_pool(maps, rois, off, k, 1 / 16, 2).sum().backward()
    assert off.grad.abs().sum() > 0


def test_deformable_conv_with_zero_offsets_equals_the_plain_conv():
    torch.manual_seed(0)
    conv = torch.nn.Conv2d(8, 16, 3, 1, 2, dilation=2, bias=False)
    deform = DeformableConv(conv)
    x = torch.randn(2, 8, 12, 14)
    assert torch.allclose(deform(x), conv(x), atol=1e-4)        # eq. (4) with dp_n = 0 is eq. (3)
    with torch.no_grad():
        deform.offset.bias.fill_(0.7)
    assert not torch.allclose(deform(x), conv(x), atol=1e-3)


def _train_on_two_drawn_frames(tmp_path, model, steps):
    """A few AdamW steps on two drawn 160x128 frames: (losses, images)."""
    from services.detector.data import VOCDataset
    from services.detector.train import TensorDataset, collate
    from tests.detector.voc_maker import make_voc

    root = make_voc(tmp_path / "voc", 2, seed=5, size=(160, 128), min_obj=30, max_obj=45, max_objects=2)
    images, targets = collate([TensorDataset(VOCDataset(root, "train"), 1.0)[i] for i in range(2)])
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    losses = []
    model.train()
    for _ in range(steps):
        loss = sum(model(images, targets).values())
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    return losses, images


@pytest.mark.parametrize("arch", ["rfcn", "rfcn_improved"])
def test_rfcn_loss_falls_on_a_tiny_set(tmp_path, arch):
    torch.manual_seed(0)
    model = build_model(ModelConfig(arch=arch, input_scale=1.0, head_channels=64))
    losses, images = _train_on_two_drawn_frames(tmp_path, model, 8)
    assert sum(losses[-3:]) / 3 < 0.7 * sum(losses[:3]) / 3, losses
    model.eval()
    with torch.inference_mode():
        out = model(images[:1])
    assert set(out[0]) == {"boxes", "scores", "labels"}
    assert out[0]["boxes"].shape[1] == 4


def test_faster_rcnn_reference_trains_and_answers_in_the_common_format(tmp_path):
    """The benchmark's reference: our normalised, pre-scaled tensors go in unchanged (no second
    resize or normalisation), the losses are finite and fall, labels come back 0-based."""
    torch.manual_seed(0)
    model = build_model(ModelConfig(arch="frcnn_mnv3", input_scale=1.0, score_threshold=0.0))
    rpn, heads = model.net.rpn, model.net.roi_heads
    assert rpn._post_nms_top_n["training"] == 300 and heads.fg_bg_sampler.batch_size_per_image == 128
    losses, images = _train_on_two_drawn_frames(tmp_path, model, 6)
    assert all(torch.isfinite(torch.tensor(losses))) and losses[-1] < losses[0], losses
    model.eval()
    with torch.inference_mode():
        out = model(images[:1])[0]
    assert set(out) == {"boxes", "scores", "labels"}
    assert out["boxes"].shape[1] == 4 and (out["labels"] >= 0).all() and (out["labels"] < 3).all()
    assert (out["boxes"][:, 2] <= 160.5).all() and (out["boxes"][:, 3] <= 128.5).all()   # not rescaled


@pytest.mark.parametrize("stride", [4, 2])
def test_centernet_heads_at_stride_4_or_2_decode_their_own_targets(stride):
    """Targets encoded at the head's stride and fed back as perfect predictions decode to the same
    boxes, at stride 4 and at the stride-2 head for small organisms (a 6x9 px urchin)."""
    from services.detector.models.centernet import CenterNet

    model = CenterNet(3, (8, 8, 8, 8), head_channels=8, head_stride=stride, score_threshold=0.5).eval()
    images = torch.zeros(1, 3, 64, 96)
    heat_logits, size, offset = model.heatmap(model.features(images)), None, None
    assert heat_logits.shape[-2:] == (64 // stride, 96 // stride)
    boxes = torch.tensor([[10.0, 20.0, 16.0, 29.0], [40.0, 8.0, 80.0, 30.0]])
    heat, batch_i, index, size_t, offset_t = model.encode_targets([{"boxes": boxes, "labels": torch.tensor([1, 0])}],
                                                                  heat_logits.shape[-2:], torch.device("cpu"))
    h, w = heat.shape[-2:]
    size = torch.zeros(1, 2, h * w)
    offset = torch.zeros(1, 2, h * w)
    size[0, :, index] = size_t.T
    offset[0, :, index] = offset_t.T
    logits = torch.where(heat >= 1.0, torch.tensor(8.0), torch.tensor(-8.0))
    out = model.decode(logits, size.reshape(1, 2, h, w), offset.reshape(1, 2, h, w))[0]
    order = torch.argsort(out["labels"], descending=True)
    assert out["labels"][order].tolist() == [1, 0]
    assert torch.allclose(out["boxes"][order], boxes, atol=1e-4)


def test_stride_2_head_grows_from_a_stride_4_model_and_starts_from_its_features():
    """`lat0` is the only new weight and starts at zero: the stride-2 features are the stride-4
    model's, upsampled, until training opens it."""
    from services.detector.train import _added_branches

    cfg4 = ModelConfig(arch="centernet", input_scale=1.0, widths=[8, 8, 16, 16], head_channels=8)
    m4 = build_model(cfg4).eval()
    m2 = build_model(ModelConfig(**{**cfg4.to_dict(), "head_stride": 2})).eval()
    result = m2.load_state_dict(m4.state_dict(), strict=False)
    assert sorted(result.missing_keys) == ["lat0.0.bias", "lat0.0.weight"] and not result.unexpected_keys
    assert _added_branches(m2, list(result.missing_keys)) == ["lat0."]
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        c1 = m4.backbone(x)[0]
        p4 = m4.lat3(m4.backbone(x)[2])
        p4 = F.interpolate(p4, size=m4.backbone(x)[1].shape[-2:]) + m4.lat2(m4.backbone(x)[1])
        p4 = F.interpolate(p4, size=c1.shape[-2:]) + m4.lat1(c1)
        up = F.interpolate(p4, scale_factor=2)
        assert torch.allclose(m2.features(x), m2.smooth(up), atol=1e-5)
    with pytest.raises(ValueError, match="head_stride"):
        build_model(ModelConfig(**{**cfg4.to_dict(), "head_stride": 8}))
