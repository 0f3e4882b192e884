"""Every protocol preset on fixed image pairs, against values computed independently."""

from __future__ import annotations

import types

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_module
from hydra.core.global_hydra import GlobalHydra
from omegaconf import OmegaConf
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from avatarkit.errors import AvatarkitError
from avatarkit.eval import lpips as lp
from avatarkit.eval.evaluate import ground_truth, measure
from avatarkit.eval.protocol import Protocol

from eval_images import subject_pair
from test_eval_lpips import reference_lpips
from test_eval_metrics import ssim_3dgs_reference

PRESETS = ["nerfbaselines", "gaussianavatars", "gart", "hugs", "gauhuman"]


def preset(name: str, *overrides: str) -> Protocol:
    GlobalHydra.instance().clear()
    with initialize_config_module("avatarkit.conf", version_base="1.3"):
        cfg = compose("eval", overrides=[f"protocol={name}", *overrides])
    return Protocol.from_dict(OmegaConf.to_container(cfg.protocol, resolve=True))


def skimage_ssim(a, b):
    return structural_similarity(a, b, gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                                 data_range=1.0, channel_axis=-1)  # fmt: skip


def psnr_channel_mean(a, b):
    return float(np.mean([peak_signal_noise_ratio(b[..., c], a[..., c], data_range=1.0) for c in range(3)]))


#: What each paper's code computes, written out per preset: (quantise?, psnr, ssim, lpips net, rescale).
EXPECTED = {
    "nerfbaselines": (True, lambda a, b: peak_signal_noise_ratio(b, a, data_range=1.0), skimage_ssim, "alex", True),
    "gaussianavatars": (False, psnr_channel_mean, ssim_3dgs_reference, "alex", False),
    "gart": (True, lambda a, b: peak_signal_noise_ratio(b, a, data_range=1.0), skimage_ssim, "alex", False),
    "hugs": (False, psnr_channel_mean, ssim_3dgs_reference, "alex", False),
    "gauhuman": (False, psnr_channel_mean, ssim_3dgs_reference, "vgg", False),
}


def test_default_protocol_is_the_nerfbaselines_preset():
    assert preset("nerfbaselines") == Protocol()
    assert Protocol().to_dict()["name"] == "nerfbaselines"


@pytest.mark.parametrize("name", PRESETS)
def test_preset_metrics_match_independent_computations(name, lpips_weights):
    protocol = preset(name)
    quantise, psnr_fn, ssim_fn, net, rescale = EXPECTED[name]
    assert (protocol.quantize, protocol.lpips.net, protocol.lpips.rescale) == (quantise, net, rescale)
    pred, gt, mask = subject_pair()
    if quantise:  # as evaluate_split does before measuring
        pred, gt = np.round(pred * 255) / 255, np.round(gt * 255) / 255
    model, _ = lp.load_lpips(net, str(lpips_weights[net]), str(lpips_weights["heads"]))
    got = measure(pred, gt, mask, protocol, model)
    assert got["psnr"] == pytest.approx(psnr_fn(pred, gt), abs=1e-9)
    assert got["ssim"] == pytest.approx(ssim_fn(pred, gt), abs=1e-4)
    to_t = lambda a: torch.as_tensor(a, dtype=torch.float32).permute(2, 0, 1)[None]  # noqa: E731
    x, y = (to_t(a) * 2 - 1 if rescale else to_t(a) for a in (pred, gt))
    ref = reference_lpips(net, torch.load(lpips_weights[net], weights_only=True),
                          torch.load(lpips_weights["heads"] / f"{net}.pth", weights_only=True), x, y)  # fmt: skip
    assert got["lpips"] == pytest.approx(float(ref[0]), rel=1e-4)
    if name == "hugs":  # also on the crop to the mask's box, last row and column excluded
        rows, cols = np.nonzero(mask.any(1))[0], np.nonzero(mask.any(0))[0]
        crop = (slice(rows[0], rows[-1]), slice(cols[0], cols[-1]))
        assert got["psnr_bbox"] == pytest.approx(psnr_channel_mean(pred[crop], gt[crop]), abs=1e-9)
        assert got["ssim_bbox"] == pytest.approx(ssim_3dgs_reference(pred[crop], gt[crop]), abs=1e-4)
        assert got["psnr_bbox"] < got["psnr"]  # the background, matched almost everywhere, is cut away
    else:
        assert set(got) == {"psnr", "ssim", "lpips"}


def test_masked_and_cropped_regions_follow_their_formulas():
    pred, gt, mask = subject_pair()
    protocol = preset("nerfbaselines", "protocol.region=mask", "protocol.extra_regions=[bbox,full]", "protocol.lpips.net=null")
    got = measure(pred, gt, mask, protocol, None)
    m = mask[..., None]
    mse = np.mean((pred * m - gt * m) ** 2)  # nerfbaselines: both images times the mask, mean over all pixels
    assert got["psnr"] == pytest.approx(-10 * np.log10(mse), abs=1e-9)
    assert got["ssim"] == pytest.approx(skimage_ssim(pred * m, gt * m), abs=1e-4)
    r, c = np.nonzero(mask)
    crop = (slice(r.min(), r.max() + 1), slice(c.min(), c.max() + 1))
    assert got["psnr_bbox"] == pytest.approx(peak_signal_noise_ratio(gt[crop], pred[crop], data_range=1.0), abs=1e-9)
    assert got["psnr_full"] == pytest.approx(peak_signal_noise_ratio(gt, pred, data_range=1.0), abs=1e-9)
    assert "lpips" not in got
    with pytest.raises(AvatarkitError, match="region 'mask' needs a foreground mask"):
        measure(pred, gt, None, protocol, None, where="frame.png")


def test_lpips_region_below_the_trunk_minimum_is_none(lpips_weights):
    pred, gt, mask = subject_pair((28, 80))
    model, _ = lp.load_lpips("alex", str(lpips_weights["alex"]), str(lpips_weights["heads"]))
    assert measure(pred, gt, mask, preset("gart"), model)["lpips"] is None


def test_ground_truth_is_recomposited_onto_the_protocol_background(tmp_path):
    from avatarkit.data.images import read_rgb, write_rgba

    _, gt, mask = subject_pair()
    fg = np.clip(gt - (1 - mask[..., None]), 0, 1) / np.maximum(mask[..., None], 1e-6)  # straight colour
    write_rgba(tmp_path / "img.png", np.concatenate([fg, mask[..., None]], -1))
    white, alpha = read_rgb(tmp_path / "img.png", (1.0, 1.0, 1.0))
    frame = types.SimpleNamespace(image_path=tmp_path / "img.png", mask_path=None)
    data = types.SimpleNamespace(background=(1.0, 1.0, 1.0), load=lambda f: (white, alpha))
    run = types.SimpleNamespace(data=data)
    black, m = ground_truth(run, frame, np.zeros(3))
    np.testing.assert_allclose(black, white - (1 - alpha[..., None]), atol=1e-6)  # fg·α + 0·(1−α)
    np.testing.assert_array_equal(m, alpha)
    same, _ = ground_truth(run, frame, np.ones(3))
    np.testing.assert_array_equal(same, white)
    # An RGB image with a separate mask: the background outside it (GauHuman on ZJU-MoCap).
    write_rgba(tmp_path / "rgb.png", np.concatenate([gt, np.ones_like(mask[..., None])], -1))
    rgb, _ = read_rgb(tmp_path / "rgb.png", (1.0, 1.0, 1.0))
    import cv2

    cv2.imwrite(str(tmp_path / "rgb3.png"), np.round(rgb[..., ::-1] * 255).astype(np.uint8))
    rgb3, _ = read_rgb(tmp_path / "rgb3.png", (1.0, 1.0, 1.0))
    frame3 = types.SimpleNamespace(image_path=tmp_path / "rgb3.png", mask_path=tmp_path / "m.png")
    run3 = types.SimpleNamespace(data=types.SimpleNamespace(background=(1.0, 1.0, 1.0), load=lambda f: (rgb3, mask)))
    out, _ = ground_truth(run3, frame3, np.array([0.0, 0.5, 0.0]))
    np.testing.assert_allclose(out, rgb3 * mask[..., None] + np.array([0.0, 0.5, 0.0]) * (1 - mask[..., None]), atol=1e-7)
    run4 = types.SimpleNamespace(data=types.SimpleNamespace(background=(1.0, 1.0, 1.0), load=lambda f: (rgb3, None)))
    with pytest.raises(AvatarkitError, match="neither alpha nor a mask"):
        ground_truth(run4, frame3, np.zeros(3))


@pytest.mark.parametrize("bad, match", [
    ({"region": "face"}, "region 'face'"),
    ({"ssim": "msssim"}, "protocol.ssim 'msssim'"),
    ({"background": [1, 2, 3]}, "protocol.background"),
    ({"typo": 1}, r"protocol: unknown key\(s\) \['typo'\]"),
    ({"tto": {"steps": -1}}, "protocol.tto.steps"),
    ({"tto": {"optimizer": "lbfgs"}}, "protocol.tto.optimizer"),
    ({"lpips": {"net": "squeeze"}}, "protocol.lpips.net"),
])  # fmt: skip
def test_bad_protocol_settings_are_refused(bad, match):
    with pytest.raises(AvatarkitError, match=match):
        Protocol.from_dict({**Protocol().to_dict(), **bad})


def test_typo_in_a_protocol_override_fails_at_composition():
    with pytest.raises(Exception, match="typo"):
        preset("gart", "protocol.typo=1")
