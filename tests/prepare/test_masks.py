import numpy as np
from PIL import Image

from dynadepth.prepare.flow import ground_truth_flow
from dynadepth.prepare.masks import motion_masks, read_user_masks


def test_automatic_masks_cover_the_moving_objects(room_video_clip, room_video_folder, tmp_path, seed):
    """Exact flow and the simulated prior: the masks must find the room's movers, including those moving
    along their epipolar lines (toward / away from / with the camera), which flow alone cannot see."""
    clip = room_video_clip
    n, h, w = clip.depth.shape
    ground_truth_flow(room_video_folder, tmp_path, n, (1, 2, 4, 8), (h, w))
    masks = motion_masks(tmp_path, n, (h, w), (1, 2, 4, 8), prior=clip.prior, K=clip.K[0])
    truth = clip.dynamic_mask
    recall = (masks & truth).sum() / truth.sum()
    flagged_static = (masks & ~truth).sum() / (~truth).sum()
    assert recall > 0.8, f"seed {seed}: recall {recall:.2f}"
    assert flagged_static < 0.35, f"seed {seed}: {flagged_static:.2f} of static pixels marked moving"
    flow_only = motion_masks(tmp_path, n, (h, w), (1, 2, 4, 8))
    assert (flow_only & truth).sum() / truth.sum() < recall


def test_user_masks_are_matched_by_name_and_resized(tmp_path):
    folder = tmp_path / "m"
    folder.mkdir()
    for k in range(3):
        image = np.zeros((20, 40), np.uint8)
        image[:, k * 10:(k + 1) * 10] = 255
        Image.fromarray(image).save(folder / f"frame_{k + 1:04d}.png")
    masks = read_user_masks(folder, ["frame_0002", "frame_0003"], [1, 2], (10, 20))
    assert masks.shape == (2, 10, 20)
    assert masks[0, :, 5:10].all() and not masks[0, :, 10:].any()
    assert masks[1, :, 10:15].all()
