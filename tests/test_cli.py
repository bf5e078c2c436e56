import json

import numpy as np
import pytest

from dynadepth.cli import main
from dynadepth.io.images import read_image
from dynadepth.io.sintel import read_dpt
from dynadepth.io.video import read_video


def test_synth_writes_the_sintel_layout(tmp_path):
    out = tmp_path / "cube"
    assert main(["synth", "cube", "-o", str(out), "--frames", "4", "--size", "24x40", "--seed", "5"]) == 0
    for folder, suffix, count in [("clean", ".png", 4), ("depth", ".dpt", 4), ("camdata_left", ".cam", 4),
                                  ("flow", ".flo", 3), ("dynamic_mask", ".png", 4), ("prior", ".npy", 4),
                                  ("occlusions", ".png", 3)]:
        names = sorted(p.name for p in (out / folder).iterdir())
        assert names == [f"frame_{k:04d}{suffix}" for k in range(1, count + 1)], folder
    assert read_image(out / "clean" / "frame_0001.png").shape == (24, 40, 3)
    assert read_dpt(out / "depth" / "frame_0004.dpt").shape == (24, 40)
    assert read_video(out / "video.mp4").shape == (4, 24, 40, 3)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["scene"] == "cube" and meta["seed"] == 5 and meta["frames"] == 4
    assert meta["prior"]["label"] == "simulated"
    assert [o["name"] for o in meta["objects"] if o["moving"]] == ["cube"]
    prior = np.load(out / "prior" / "frame_0002.npy")
    assert prior.dtype == np.float32 and prior.shape == (24, 40) and np.all(prior > 0)


def test_bad_arguments_give_clear_errors(tmp_path, capsys):
    assert main(["synth", "room", "-o", str(tmp_path), "--frames", "1"]) != 0
    assert "at least 2" in capsys.readouterr().err
    try:
        main(["synth", "room", "-o", str(tmp_path), "--size", "big"])
    except SystemExit as exc:
        assert exc.code == 2
    assert "HxW" in capsys.readouterr().err


def test_our_errors_are_one_line_and_anything_else_shows_its_traceback(monkeypatch, capsys):
    from dynadepth import cli
    from dynadepth.io.errors import DynadepthError, FormatError, UsageError

    def failing(exc):
        def command(args):
            raise exc
        return command

    for exc in (UsageError("--thing 3: use 1 or 2"), FormatError("a.json", "broken"), DynadepthError("no"),
                PermissionError(13, "Permission denied", "/ws")):
        monkeypatch.setitem(cli.COMMANDS, "doctor", failing(exc))
        assert cli.main(["doctor"]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and "Traceback" not in err, err
    for exc in (KeyError("frames"), ValueError("operands could not be broadcast"), RuntimeError("CUDA error")):
        monkeypatch.setitem(cli.COMMANDS, "doctor", failing(exc))
        assert cli.main(["doctor"]) == 1
        err = capsys.readouterr().err
        assert "Traceback" in err and "fault of dynadepth" in err, err
    assert issubclass(UsageError, ValueError) and issubclass(FormatError, ValueError)  # `except ValueError` holds


def test_options_named_in_library_messages_become_the_command_lines_flags():
    from dynadepth.cli import build_parser
    from dynadepth.cli.common import OptionFlags

    flags = OptionFlags(build_parser())
    flags.command = "run"
    assert flags.render("`prior_size=320`: a fixed input; leave `prior_size` out") == \
        "--prior-size 320: a fixed input; leave --prior-size out"
    assert flags.render("run without `resume`") == "run without --resume"
    assert flags.render("use `device=cpu`") == "use --set device=cpu"  # a config field, no flag of its own
    assert flags.render("`motion=mlp`") == "--motion mlp"  # a flag and a field: the flag
    assert flags.render("`keyframe_masks=DIR`") == "--keyframe-masks DIR"  # another command's flag
    kept = "run `dynadepth run INPUT -o WS --until cameras`, not `frobnicate`"
    assert flags.render(kept) == kept


def test_a_library_error_names_the_option_and_the_cli_shows_its_flag(room_folder, tmp_path, capsys):
    """`prior=sfm` with exact cameras: the library's message names the options as a Python caller passes
    them, the CLI's the flags."""
    from dynadepth.config import make_config
    from dynadepth.io.errors import UsageError
    from dynadepth.pipeline import RunOptions, run

    with pytest.raises(UsageError) as info:
        run(room_folder, tmp_path / "api", make_config("smoke"), options=RunOptions(prior="sfm", cameras="gt"))
    assert "`prior=sfm`" in str(info.value) and "`cameras=sfm`" in str(info.value) and "--" not in str(info.value)
    assert main(["run", str(room_folder), "-o", str(tmp_path / "cli"), "--prior", "sfm", "--cameras", "gt"]) == 2
    err = capsys.readouterr().err
    assert "--prior sfm needs SfM cameras (--cameras sfm)" in err and "`" not in err, err
