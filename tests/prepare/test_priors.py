import cv2
import numpy as np
import pytest
import torch

from dynadepth.io.errors import FormatError
from dynadepth.prepare.priors import NetworkPrior, densify, disparity_to_depth, folder_prior, parse_prior

NAMES = ["frame_0001", "frame_0002"]


@pytest.mark.parametrize("suffix", [".npy", ".npz", ".png", ".exr"])
def test_folder_priors_read_every_format(tmp_path, suffix):
    rng = np.random.default_rng(0)
    truth = [rng.uniform(1, 9, (12, 16)).astype(np.float32) for _ in NAMES]
    for name, d in zip(NAMES, truth, strict=True):
        path = tmp_path / f"{name}{suffix}"
        if suffix == ".npy":
            np.save(path, d)
        elif suffix == ".npz":
            np.savez(path, depth=d)
        elif suffix == ".png":
            cv2.imwrite(str(path), np.rint(d * 1000).astype(np.uint16))
        else:
            import OpenEXR

            OpenEXR.File({"type": OpenEXR.scanlineimage}, {"Z": d}).write(str(path))
    loaded = folder_prior(tmp_path, NAMES, [0, 1], "depth")
    for (_, got), want in zip(loaded, truth, strict=True):
        tolerance = 1e-3 if suffix == ".png" else 1e-6
        np.testing.assert_allclose(got / (1000 if suffix == ".png" else 1), want, atol=tolerance)


def test_disparity_becomes_depth_with_a_positive_clamp(tmp_path):
    disparity = np.array([[2.0, 0.5], [0.0, -1.0]], np.float32)
    depth = disparity_to_depth(disparity)
    assert depth[0, 0] == pytest.approx(0.5) and depth[0, 1] == pytest.approx(2.0)
    assert np.all(np.isfinite(depth)) and np.all(depth > 0) and depth[1, 0] == depth[1, 1]
    np.save(tmp_path / "frame_0001.npy", disparity)
    np.save(tmp_path / "frame_0002.npy", disparity)
    assert folder_prior(tmp_path, NAMES, [0, 1], "disparity")[0][1][0, 1] == pytest.approx(2.0)


def test_nan_in_a_prior_names_the_file(tmp_path):
    for name in NAMES:
        d = np.ones((4, 4), np.float32)
        if name == "frame_0002":
            d[1, 1] = np.nan
        np.save(tmp_path / f"{name}.npy", d)
    with pytest.raises(FormatError, match=r"frame_0002\.npy: the prior has 1 NaN"):
        folder_prior(tmp_path, NAMES, [0, 1], "depth")
    with pytest.raises(ValueError, match="hf needs an argument"):
        parse_prior("hf")


def _sparse_static_depth(clip, i: int, rng_seed: int, count: int = 400):
    """Frame i's image (uint8), and ``count`` random static pixels (uv) with their true depth."""
    rng = np.random.default_rng(rng_seed)
    _h, w = clip.depth.shape[1:]
    static = np.flatnonzero(~clip.dynamic_mask[i].ravel())
    pick = rng.choice(static, count, replace=False)
    uv = np.stack([pick % w, pick // w], 1).astype(np.float32)
    return np.rint(clip.rgb[i] * 255).astype(np.uint8), uv, clip.depth[i].ravel()[pick].astype(np.float64)


def test_densified_sparse_depth_follows_the_true_depth(room_video_clip, seed):
    clip = room_video_clip
    i = 5
    image, uv, depth = _sparse_static_depth(clip, i, 0)
    dense = densify(image, uv, depth, clip.dynamic_mask[i])
    rel = np.abs(dense / clip.depth[i] - 1)[~clip.dynamic_mask[i]]
    assert np.median(rel) < 0.08, f"seed {seed}: median relative error {np.median(rel):.3f}"


def test_a_badly_triangulated_sparse_point_does_not_spread_near_zero_depth(room_video_clip):
    clip = room_video_clip
    i = 5
    image, uv, depth = _sparse_static_depth(clip, i, 1)
    depth[:3] = [3e-8, 1e-3, 1e4]  # SfM points triangulated on (or beyond) the camera plane
    dense = densify(image, uv, depth, clip.dynamic_mask[i])
    inliers = depth[3:]
    # the interpolation keeps to the range of the points it uses: none of the three outliers is used
    assert dense.min() >= 0.99 * inliers.min() and dense.max() <= 1.01 * inliers.max()
    clean = densify(image, uv[3:], inliers, clip.dynamic_mask[i])
    assert np.allclose(dense, clean, rtol=1e-4)
    # without the rejection the near-zero point fills its neighbourhood
    raw = densify(image, uv, depth, clip.dynamic_mask[i], outlier_ratio=np.inf)
    assert raw.min() < 0.1 * inliers.min()


def _tiny_depth_anything(folder):
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config, DPTImageProcessor

    backbone = Dinov2Config(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, intermediate_size=64,
                            image_size=56, patch_size=14, out_features=["stage1", "stage2", "stage3", "stage4"],
                            reshape_hidden_states=False)
    config = DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=32, neck_hidden_sizes=[8, 16, 32, 32],
                                 fusion_hidden_size=16, head_hidden_size=8, patch_size=14)
    torch.manual_seed(0)
    model = DepthAnythingForDepthEstimation(config).eval()
    with torch.no_grad():  # an untrained head outputs ~0; make its disparity clearly positive
        model.head.conv3.bias.fill_(1.0)
    model.save_pretrained(folder)
    DPTImageProcessor(size={"height": 56, "width": 56}, keep_aspect_ratio=True, ensure_multiple_of=14,
                      image_mean=[0.485, 0.456, 0.406], image_std=[0.229, 0.224, 0.225]).save_pretrained(folder)
    return model


@pytest.mark.needs("transformers")
def test_transformers_depth_models_load_from_a_local_folder(tmp_path):
    import torch.nn.functional as F

    model = _tiny_depth_anything(tmp_path / "da")
    image = np.random.default_rng(0).integers(0, 255, (40, 72, 3)).astype(np.uint8)
    net = NetworkPrior("hf", str(tmp_path / "da"))
    depth = net(image)
    assert depth.shape == (40, 72) and np.all(depth > 0)
    # The processor's contract, restated: shorter side 56, sides multiples of 14, ImageNet normalisation.
    x = torch.from_numpy(image).permute(2, 0, 1)[None].float() / 255
    x = F.interpolate(x, size=(56, 98), mode="bicubic", align_corners=False)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    with torch.no_grad():
        raw = model(pixel_values=(x - mean) / std).predicted_depth[:, None]
        raw = F.interpolate(raw, size=(40, 72), mode="bicubic", align_corners=False)[0, 0]
    np.testing.assert_allclose(depth, disparity_to_depth(raw.numpy()), rtol=1e-4)


@pytest.mark.needs("transformers")
def test_finetuning_starts_at_the_network_prior_and_trains_its_weights(tmp_path):
    from dynadepth.model.depth import FinetuneDepth
    from dynadepth.model.pretrained import load_network

    _tiny_depth_anything(tmp_path / "da")
    image = np.random.default_rng(1).integers(0, 255, (40, 72, 3)).astype(np.uint8)
    prior = NetworkPrior("hf", str(tmp_path / "da"))(image)
    model = FinetuneDepth(load_network("hf", str(tmp_path / "da")))
    x = torch.from_numpy(image).permute(2, 0, 1)[None].float() / 255
    out = model(torch.tensor([0]), x, torch.from_numpy(prior)[None, None])
    np.testing.assert_allclose(out[0, 0].detach().numpy(), prior, rtol=1e-5)
    out.log().mean().backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and any(g.abs().sum() > 0 for g in grads)


@pytest.mark.needs("transformers")
def test_a_missing_hf_model_says_what_to_do(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(RuntimeError, match="`prior=sfm`"):
        NetworkPrior("hf", str(tmp_path / "no-such-model"))


@pytest.mark.needs("timm")
def test_midas_checkpoints_load_through_the_user_path(tmp_path):
    from dynadepth.model.midas import MiDaS

    torch.manual_seed(0)
    model = MiDaS("v21_small").eval()
    with torch.no_grad():
        model.scratch.output_conv[4].bias.fill_(0.5)
    torch.save(model.state_dict(), tmp_path / "midas_v21_small_256.pt")
    net = NetworkPrior("midas", str(tmp_path / "midas_v21_small_256.pt"))
    assert net.net.model.arch == "v21_small" and net.net.short == 256
    image = np.random.default_rng(0).integers(0, 255, (48, 80, 3)).astype(np.uint8)
    depth = net(image)
    assert depth.shape == (48, 80) and np.all(depth > 0)
    import torch.nn.functional as F

    x = F.interpolate(torch.from_numpy(image).permute(2, 0, 1)[None].float() / 255, size=(256, 416), mode="bicubic",
                      align_corners=False)  # shorter side 256, multiples of 32
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    x = (x - mean) / torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    with torch.no_grad():
        raw = F.interpolate(model(x)[:, None], size=(48, 80), mode="bicubic", align_corners=False)[0, 0].numpy()
    np.testing.assert_allclose(depth, disparity_to_depth(raw), rtol=1e-4)
    (tmp_path / "bad.pt").write_bytes(b"junk")
    with pytest.raises(FormatError, match=r"bad\.pt"):
        NetworkPrior("midas", str(tmp_path / "bad.pt"))


def test_a_prior_that_cannot_run_fails_before_any_stage(room_video_folder, tmp_path, capsys):
    from dynadepth.cli import main

    ws = tmp_path / "ws"
    for spec, message in ((f"hf:{tmp_path / 'no-model'}", "no folder"), ("midas:missing.pt", "no checkpoint file"),
                          (f"folder:{tmp_path / 'none'}", "no folder")):
        assert main(["run", str(room_video_folder / "video.mp4"), "-o", str(ws), "--prior", spec]) == 2
        assert message in capsys.readouterr().err
        assert not (ws / "frames").exists()  # nothing was computed first
    empty = tmp_path / "empty-model"
    empty.mkdir()
    assert main(["run", str(room_video_folder / "video.mp4"), "-o", str(ws), "--prior", f"hf:{empty}"]) == 2
    assert "has no config.json" in capsys.readouterr().err


def test_a_prior_is_added_with_one_registry_entry(room_folder, tmp_path, monkeypatch, capsys):
    """A `constant` prior (every pixel at depth 2) through `dynadepth run`: the help lists it, the prior stage
    writes it and fingerprints its setting, the training starts from it."""
    import json

    from dynadepth.cli import main
    from dynadepth.io.atomic import save_npy
    from dynadepth.prepare import priors

    def constant(arg, ctx):
        for name in ctx.names:
            save_npy(ctx.out / f"{name}.npy", np.full(ctx.size, float(arg), np.float32))
        return False

    kind = priors.PriorKind("constant", "constant:DEPTH", constant, example="2.0",
                            settings=lambda arg, ctx: {"depth": float(arg)},
                            ready=lambda given: (bool(given), f"{len(given)} files given"))
    monkeypatch.setitem(priors.PRIORS, "constant", kind)
    from dynadepth import doctor

    assert doctor.capabilities([])["priors"]["constant:DEPTH"] == {"ready": False, "note": "0 files given"}
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    assert "constant:DEPTH" in capsys.readouterr().out
    ws = tmp_path / "ws"
    assert main(["run", str(room_folder), "-o", str(ws), "--prior", "constant:2", "--preset", "smoke"]) == 0
    prior = np.load(ws / "prior" / "frame_0001.npy")
    assert prior.shape == (48, 80) and np.all(prior == 2.0)
    assert json.loads((ws / "stages.json").read_text())["prior"]["settings"]["depth"] == 2.0
    assert main(["run", str(room_folder), "-o", str(ws), "--prior", "constant", "--preset", "smoke"]) == 2
    assert "constant needs an argument, e.g. constant:2.0" in capsys.readouterr().err
