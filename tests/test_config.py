"""The nested training config: five sections, fields named flat or as section.field, the runtime section
outside the run's identity."""

import pytest

from dynadepth.config import PRESETS, SECTIONS, TrainConfig, locate, make_config


def test_every_field_has_one_home_and_one_flat_name():
    config = TrainConfig()
    flat = config.to_dict()
    assert len(flat) == sum(len(vars(getattr(config, s))) for s in SECTIONS)  # no name shared by two sections
    for name in flat:
        section, leaf = locate(name)
        assert getattr(getattr(config, section), leaf) == (tuple(flat[name]) if isinstance(flat[name], list)
                                                           else flat[name])
    assert locate("motion") == ("motion", "model") and locate("depth_model") == ("depth", "model")
    for preset in PRESETS.values():  # every preset names real fields
        assert all(locate(k) for k in preset)


def test_set_takes_flat_and_dotted_names_and_refuses_others():
    config = make_config("fast", ["alpha=0.5", "schedule.pixels=64", "motion=static"])
    assert config.losses.alpha == 0.5 and config.schedule.pixels == 64 and config.motion.model == "static"
    assert config.losses.beta == PRESETS["fast"]["beta"]  # the preset's value where nothing was set
    with pytest.raises(ValueError, match="`set='nonsense=1'`"):
        make_config("fast", ["nonsense=1"])
    with pytest.raises(ValueError, match=r"`set='losses\.pixels=1'`"):
        make_config("fast", ["losses.pixels=1"])  # a real field, but not in that section


def test_the_identity_is_every_section_but_runtime():
    config = make_config("fast")
    moved = config.replace(device="cpu:0", checkpoint_minutes=0.5, bf16="false")
    assert moved.identity() == config.identity() and moved.to_dict() != config.to_dict()
    changed = config.replace(alpha=0.2)
    assert changed.identity() != config.identity() and changed.losses.alpha == 0.2 and config.losses.alpha == 0.1
    assert set(config.to_dict()) - set(config.identity()) == {"bf16", "bf16_depth", "device", "checkpoint_minutes",
                                                              "segment_overlap",  # at 16: as before it existed
                                                              "mlp_width",  # at 256: likewise
                                                              "finetune_scales"}  # at False: likewise


def test_fields_added_later_leave_the_identity_of_the_runs_before_them_alone():
    """A smoke run's identity has no trace of the schedule-per-frame and segment fields at their neutral
    values (so its fingerprint and checkpoints stay valid), and has them once they change anything."""
    smoke = make_config("smoke").identity()
    assert not {"pairs_per_frame", "segment_frames", "segment_overlap"} & set(smoke)
    segmented = make_config("smoke", segment_frames=100, segment_overlap=12).identity()
    assert segmented["segment_frames"] == 100 and segmented["segment_overlap"] == 12
    fast = make_config("fast")
    assert fast.for_clip(48).identity() == fast.replace(pairs_per_frame=0.0, segment_frames=0).identity()
    assert fast.for_clip(48).schedule.pairs_per_epoch == 600 and fast.for_clip(90).schedule.pairs_per_epoch == 900
    # the MLP's width, at the paper's 256 every run had before it could be set, is left out; set, it is kept
    assert "mlp_width" not in fast.identity() and "mlp_width" not in fast.for_clip(48).identity()
    narrow = make_config("fast", ["mlp_width=128"])
    assert narrow.for_clip(48).identity()["mlp_width"] == 128 and narrow.for_clip(48).motion.mlp_width == 128


@pytest.mark.parametrize("value", ["4", "0", "-256"])
def test_an_mlp_too_narrow_is_refused_with_the_range(value):
    with pytest.raises(ValueError, match=r"mlp_width.*at least 8"):
        make_config("fast", [f"mlp_width={value}"])


def test_run_names_what_a_prior_changes_in_the_preset(room_folder, tmp_path, capsys):
    from dynadepth.cli import main

    assert main(["run", str(room_folder), "-o", str(tmp_path / "ws"), "--prior", "sfm", "--set", "lr_depth=1e-5",
                 "--until", "frames"]) == 0
    line = next(li for li in capsys.readouterr().out.splitlines() if li.startswith("preset fast with --prior sfm"))
    assert "static_mask=True" in line and "lr_depth=1e-05" in line  # the value the run uses, --set included


def test_fine_tuning_gets_the_fast_presets_gentler_rate_unless_set_by_hand():
    from dynadepth.optimize.train_config import requested_config

    fast = requested_config("fast")
    tuned = requested_config("fast", ["depth_model=finetune"])
    assert tuned.depth.lr_depth == pytest.approx(2e-5) and fast.depth.lr_depth == pytest.approx(6e-4)
    assert requested_config("fast", depth_model="finetune").depth.lr_depth == pytest.approx(2e-5)  # as the CLI sets it
    assert requested_config("fast", ["depth_model=finetune", "lr_depth=1e-4"]).depth.lr_depth == pytest.approx(1e-4)
    assert requested_config("fast", ["lr_depth=1e-4", "depth_model=finetune"]).depth.lr_depth == pytest.approx(1e-4)
    paper = requested_config("paper").depth.lr_depth
    assert requested_config("paper", ["depth_model=finetune"]).depth.lr_depth == paper
