"""`dynadepth viz` and the HTML report, on a workspace made of a synthetic clip's exact ground truth."""

import shutil
import time

import numpy as np
import pytest

from dynadepth.cli import main
from dynadepth.export import load_results, projected_scene_flow
from dynadepth.io.images import read_image
from dynadepth.viz.outputs import prior_scene_flow, reproject, xt_slice


def test_xt_slice_is_one_row_over_time():
    frames = np.arange(3 * 4 * 5 * 3).reshape(3, 4, 5, 3)
    assert np.array_equal(xt_slice(frames, 2), frames[:, 2])
    with pytest.raises(ValueError, match="rows 0-3"):
        xt_slice(frames, 4)


def test_reprojection_with_true_depth_puts_static_pixels_where_the_reference_sees_them(truth_workspace, room_clip,
                                                                                        seed):
    results = load_results(truth_workspace)
    reference = room_clip.frames - 1  # the widest baseline from frame 0: depth errors show as misplacement
    assert np.array_equal(reproject(results, reference)[reference], results.images[reference])
    # Encode each pixel's own (u, v) in its colour, re-project frame 0, and read where each source pixel
    # landed; the exact flow 0 -> reference says where it should land.
    height, width = results.depth.shape[1:]
    vs, us = np.mgrid[0:height, 0:width]
    results.images[0] = np.stack([us, vs, np.full_like(us, 255)], -1).astype(np.uint8)
    flow, visible = room_clip.flow(0, reference)
    still = visible & ~room_clip.dynamic_mask[0]

    def landing_error(depth):
        moved = reproject(results, reference, depth)[0].astype(int)
        landed = moved[..., 2] == 255
        pv, pu = np.nonzero(landed)
        su, sv = moved[landed][:, 0], moved[landed][:, 1]
        keep = still[sv, su]
        target = np.stack([su + flow[sv, su, 0], sv + flow[sv, su, 1]], 1)[keep]
        return np.mean(np.linalg.norm(target - np.stack([pu, pv], 1)[keep], axis=1)), keep.sum()

    true_error, count = landing_error(results.depth)
    prior_error, _ = landing_error(room_clip.prior.astype(np.float32))
    assert count > 0.2 * height * width and true_error <= 0.75, f"seed {seed}: {true_error}"
    assert prior_error > 2 * max(true_error, 0.25), f"seed {seed}: {true_error} vs prior {prior_error}"


def test_scene_flow_from_true_depth_and_flow_is_the_true_scene_flow(room_clip, seed):
    clip, i = room_clip, 3
    flow, visible = clip.flow(i, i + 1)
    S = prior_scene_flow(clip.depth[i:i + 2], flow, visible, clip.K[i], clip.world_from_cam[i], clip.K[i + 1],
                         clip.world_from_cam[i + 1])
    truth = clip.scene_flow(i, i + 1)
    inner = visible.copy()
    inner[:2], inner[-2:], inner[:, :2], inner[:, -2:] = False, False, False, False
    error = np.linalg.norm(S - truth, axis=-1)
    moving = inner & clip.dynamic_mask[i]
    # Bilinear lookups of the next frame's points leave millimetres; the moving objects move centimetres.
    assert np.median(error[inner]) < 5e-3, f"seed {seed}"
    assert np.median(error[moving]) < 0.1 * np.median(np.linalg.norm(truth[moving], axis=-1)), f"seed {seed}"
    still = projected_scene_flow(truth, clip.depth[i], clip.K[i], clip.world_from_cam[i])
    assert np.abs(still[~clip.dynamic_mask[i]]).max() < 1e-6  # static pixels: no scene flow, white


def _browser():
    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    chromium, driver = shutil.which("chromium"), shutil.which("chromedriver")
    if not chromium or not driver:
        pytest.skip("headless Chromium not found: apt-get install chromium chromium-driver (`make test` does "
                    "it when run as root)")
    options = Options()
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--allow-file-access-from-files"):
        options.add_argument(flag)
    options.binary_location = chromium
    return webdriver.Chrome(service=Service(driver), options=options)


@pytest.mark.browser
def test_the_report_opens_from_disk_and_its_images_and_videos_load(truth_workspace):
    assert main(["viz", str(truth_workspace)]) == 0
    report = truth_workspace / "report.html"
    xt = read_image(next((truth_workspace / "out" / "viz").glob("xt_row_*.png")))
    assert xt.shape[1] == 3 * load_results(truth_workspace).images.shape[2] + 2 * 4  # input | prior | ours
    browser = _browser()
    try:
        browser.get(report.resolve().as_uri())
        deadline = time.time() + 20
        while True:
            images = browser.execute_script(
                "return Array.from(document.images).map(i => [i.getAttribute('src'), i.complete, i.naturalWidth])")
            videos = browser.execute_script(
                "return Array.from(document.querySelectorAll('video')).map(v => [v.getAttribute('src'), "
                "v.readyState, v.error ? v.error.code : 0, v.videoWidth])")
            if all(v[1] >= 1 for v in videos) or time.time() > deadline:
                break
            time.sleep(0.2)
        svg = browser.execute_script("return document.querySelectorAll('svg polyline').length")
    finally:
        browser.quit()
    names = {v[0].split("/")[-1] for v in videos}
    assert {"input.mp4", "side_by_side.mp4", "depth.mp4", "disparity.mp4", "reprojected.mp4",
            "scene_flow.mp4"} <= names
    assert all(v[1] >= 1 and v[2] == 0 and v[3] > 0 for v in videos), videos  # metadata loaded, no error
    assert images and all(complete and width > 0 for _, complete, width in images), images
    assert svg == 4  # total, flow_2d, disparity, prior (static is zero throughout)


@pytest.mark.needs("rerun")
def test_the_rerun_recording_holds_the_cameras_points_depth_and_scene_flow(truth_workspace, room_clip):
    import rerun.chunk as chunk

    from dynadepth.export import world_points

    assert main(["view", str(truth_workspace), "--stride", "4"]) == 0
    path = truth_workspace / "out" / "scene.rrd"
    tables = {}
    for c in chunk.RrdReader(path).stream():
        batch = c.to_record_batch()
        names = batch.schema.names
        frames = batch.column(names.index("frame")).to_pylist() if "frame" in names else [None] * batch.num_rows
        for name in names:
            if name == "log_time" or name.startswith("rerun.controls"):
                continue
            for f, v in zip(frames, batch.column(names.index(name)).to_pylist(), strict=True):
                tables.setdefault((c.entity_path, name), {})[f] = v
    results = load_results(truth_workspace)
    translations = tables[("/world/camera", "Transform3D:translation")]
    assert sorted(translations) == list(range(room_clip.frames))
    assert np.allclose(translations[3], results.world_from_cam[3][:3, 3], atol=1e-5)
    points = np.array(tables[("/world/points", "Points3D:positions")][2])
    expected = world_points(results.depth[2], results.K[2], results.world_from_cam[2])[::4, ::4].reshape(-1, 3)
    assert points.shape == expected.shape and np.allclose(points, expected, atol=1e-4)
    arrows = tables[("/world/scene_flow", "Arrows3D:vectors")]
    assert len(arrows) == room_clip.frames - 1 and all(len(a) > 0 for a in arrows.values())  # the movers
    assert any(k[0] == "/world/camera/image/depth" for k in tables)
