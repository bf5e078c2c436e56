"""`dynadepth viz` and the HTML report, on a workspace made of a synthetic clip's exact ground truth."""

import shutil
import time

import numpy as np
import pytest

from dynadepth.cli import main
from dynadepth.export import load_results, projected_scene_flow
from dynadepth.io.images import read_image
from dynadepth.viz.outputs import prior_scene_flow, reproject, xt_slice
from dynadepth.viz.report import camera_path_svg, summary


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
        svg = browser.execute_script("return document.querySelectorAll('svg[aria-label=\"loss curves\"] polyline')"
                                     ".length")
        circles = browser.execute_script("return document.querySelectorAll('svg[aria-label=\"camera path\"] "
                                         "circle.registered').length")
        consistency = browser.execute_script("return document.querySelectorAll('svg[aria-label=\"static "
                                             "consistency\"] polyline').length")
        first_heading = browser.execute_script("return document.querySelector('h2').textContent")
        summary_text = browser.execute_script("return document.querySelector('table.summary').textContent")
    finally:
        browser.quit()
    names = {v[0].split("/")[-1] for v in videos}
    assert {"input.mp4", "side_by_side.mp4", "depth.mp4", "disparity.mp4", "reprojected.mp4",
            "scene_flow.mp4"} <= names
    assert all(v[1] >= 1 and v[2] == 0 and v[3] > 0 for v in videos), videos  # metadata loaded, no error
    assert images and all(complete and width > 0 for _, complete, width in images), images
    assert svg == 4  # total, flow_2d, disparity, prior (static is zero throughout)
    clip = load_results(truth_workspace)
    assert circles == len(clip.names) and consistency == 2  # every camera registered; prior and ours
    stills = [src for src, _, _ in images if "/stills/" in src]
    assert len(stills) == 3 and first_heading.startswith("Frames")  # the stills come before any video
    assert f"{len(clip.names)} of {len(clip.names)} registered" in summary_text


def test_per_frame_consistency_is_near_zero_for_exact_depth_and_high_for_the_prior(truth_workspace, seed):
    import json

    assert main(["viz", str(truth_workspace)]) == 0
    per_frame = json.loads((truth_workspace / "out" / "viz" / "consistency.json").read_text())
    n = len(load_results(truth_workspace).names)
    assert len(per_frame["ours"]) == len(per_frame["prior"]) == len(per_frame["pairs"]) == n - 1
    # exact depth, cameras and flow: the static scene agrees up to bilinear lookups at depth edges
    assert max(per_frame["ours"]) < 2e-3, f"seed {seed}: {per_frame['ours']}"
    # the simulated prior is distorted differently in every frame
    assert min(per_frame["prior"]) > 5 * max(per_frame["ours"]), f"seed {seed}: {per_frame}"


def test_the_spatial_noise_of_ours_and_the_prior_is_recorded_from_the_clip(truth_workspace, room_clip):
    """consistency.json's roughness: that of the clip's exact depth (what 'ours' holds here) and of its
    simulated prior, from the clip's own arrays, over its static pixels; the report says both."""
    import json

    from dynadepth.metrics.roughness import log_depth_roughness

    assert main(["viz", str(truth_workspace)]) == 0
    rough = json.loads((truth_workspace / "out" / "viz" / "consistency.json").read_text())["roughness"]
    clip = room_clip
    frames = np.rint(np.clip(clip.rgb, 0, 1) * 255).astype(np.uint8)  # as the workspace's PNG frames hold them
    exact = log_depth_roughness(clip.depth.astype(np.float32), frames, clip.dynamic_mask)
    prior = log_depth_roughness(clip.prior.astype(np.float32), frames, clip.dynamic_mask)
    assert rough["ours"] == pytest.approx(exact, rel=1e-3) and rough["prior"] == pytest.approx(prior, rel=1e-3)
    assert rough["ours"] != pytest.approx(rough["prior"], rel=0.05)
    report = (truth_workspace / "report.html").read_text()
    assert f"ours {rough['ours']:.4f}, the prior {rough['prior']:.4f}" in report
    blocks = json.loads((truth_workspace / "out" / "viz" / "consistency.json").read_text())["roughness_blocks"]
    coarse = log_depth_roughness(clip.prior.astype(np.float32), frames, clip.dynamic_mask, scale=4)
    assert coarse is not None and blocks["4"]["prior"] == pytest.approx(coarse, rel=1e-3), blocks
    assert set(blocks) == {"4", "8"}


def test_the_temporal_alignment_error_is_near_zero_for_exact_depth_and_high_for_the_prior(truth_workspace,
                                                                                          room_clip):
    """consistency.json's tae: exact depth, cameras and flow agree both ways up to bilinear lookups at depth
    edges; the simulated prior, distorted differently in every frame, does not; the report says both."""
    import json

    assert main(["viz", str(truth_workspace)]) == 0
    tae = json.loads((truth_workspace / "out" / "viz" / "consistency.json").read_text())["tae"]
    assert tae["ours"] < 5e-3, tae
    # the clip's prior is the truth times a smooth per-frame distortion of a few percent
    assert tae["prior"] > 5 * tae["ours"] and tae["prior"] > 0.01, tae
    report = (truth_workspace / "report.html").read_text()
    assert f"ours {tae['ours']:.4f}, the prior {tae['prior']:.4f}" in report


def _poses(centres, forward=(0.0, 0.0, 1.0)):
    """Cameras at ``centres`` (RDF: x right, y down, z ahead), all looking along ``forward``."""
    z = np.asarray(forward, float) / np.linalg.norm(forward)
    x = np.cross([0.0, 1.0, 0.0], z)  # right of the view, y down
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    out = []
    for c in centres:
        T = np.eye(4)
        T[:3, :3] = np.stack([x, y, z], axis=1)
        T[:3, 3] = c
        out.append(T.tolist())
    return out


def _circles(svg):
    import re

    return [(float(cx), float(cy), cls) for cls, cx, cy in
            re.findall(r'<circle class="(\w+)" cx="([-\d.]+)" cy="([-\d.]+)"', svg)]


def test_the_camera_path_is_drawn_from_above_with_interpolated_frames_marked():
    # walking right then ahead: from above, right is +x on the page and ahead is up (smaller y)
    centres = [(0, 0, 0), (1, 0, 0), (2, 0, 0), (2, 0, 1), (2, 0, 2)]
    frames = [{"name": f"frame_{i + 1:04d}", "world_from_cam": T, "registered": i != 3}
              for i, T in enumerate(_poses(centres))]
    dots = _circles(camera_path_svg({"frames": frames}))
    assert [c for _, _, c in dots] == ["registered"] * 3 + ["interpolated", "registered"]
    xs, ys = [x for x, _, _ in dots], [y for _, y, _ in dots]
    assert xs[0] < xs[1] < xs[2] and abs(xs[2] - xs[4]) < 1e-6 and abs(ys[0] - ys[2]) < 1e-6
    assert ys[2] > ys[3] > ys[4]
    # the same walk in a world turned upside down (y up, as some SfM frames are): the page is the same
    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    turned = [dict(f, world_from_cam=(flip @ np.array(f["world_from_cam"])).tolist()) for f in frames]
    assert np.allclose([d[:2] for d in _circles(camera_path_svg({"frames": turned}))], [d[:2] for d in dots])


def test_the_summary_reads_the_run_from_its_files(room_folder, tmp_path):
    import json

    ws = tmp_path / "ws"
    assert main(["run", str(room_folder), "-o", str(ws), "--preset", "smoke", "--set", "joint_epochs=1"]) == 0
    facts = summary(ws)
    metrics = json.loads((ws / "metrics.json").read_text())
    stages = json.loads((ws / "stages.json").read_text())
    assert facts["frames"] == 12 and facts["size"] == "80x48" and facts["input"] == str(room_folder.resolve())
    assert facts["registered"] == facts["cameras"] == 12
    assert facts["camera_motion"] == "translating" and facts["overlay"] == 0.0  # the room dollies; no logo
    assert set(facts["seconds"]) == set(stages)
    assert facts["l1_rel"]["ours full"] == metrics["final"]["full"]["l1_rel"]
    assert metrics["scale_method"] == "median"  # the evaluation names its scale
    assert facts["l1_rel"]["prior dynamic"] == metrics["init"]["dynamic"]["l1_rel"]
    assert "fp32" in facts["precision"] or "bf16" in facts["precision"]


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


@pytest.mark.parametrize(("low", "high"), [(0, 37), (0, 8), (1, 700), (0, 0.013), (-3, 3)])
def test_chart_ticks_are_round_and_inside_the_range(low, high):
    from dynadepth.viz.report import nice_ticks

    ticks = nice_ticks(low, high)
    steps = np.diff(ticks)
    assert len(ticks) >= 3 and np.allclose(steps, steps[0])
    mantissa = steps[0] / 10 ** np.floor(np.log10(steps[0]))
    assert min(abs(mantissa - m) for m in (1, 2, 5)) < 1e-9
    assert low <= ticks[0] < low + steps[0] + 1e-12 and high - steps[0] - 1e-12 < ticks[-1] <= high


def test_the_report_draws_every_loss_term_the_trainer_logs():
    """The loss chart's terms are the trainer's (TERMS): L_anchor, added after the chart was written, is drawn
    when a run used it; a term that stayed zero is left out."""
    from dynadepth.optimize.objective import TERMS
    from dynadepth.viz.report import loss_svg

    history = [{"step": s, "phase": "joint", **{t: 1.0 / s for t in TERMS}, "static": 0.0} for s in range(1, 6)]
    svg = loss_svg(history)
    for term in TERMS:
        assert (f">{term}</text>" in svg) == (term != "static"), term
