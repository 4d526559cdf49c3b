"""Errors a user reads: one clear line each, no traceback (bags, params files, demo options), and the replay's
summary names what it counts."""

from __future__ import annotations

import shutil

import pytest
from test_pipeline_support import loop_drive, write_bag

from spherevlad_ros.cli import main as cli_main
from spherevlad_ros.io.bags import BagCorruptError, bag_info, iter_messages


@pytest.fixture(scope="module")
def good_bag(tmp_path_factory):
    return write_bag(tmp_path_factory.mktemp("good") / "drive", loop_drive(laps=0.2, step=2.0, density=0.05), "mcap")


def _replay_error(capsys, *args: str) -> str:
    code = cli_main(["replay", *args, "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code != 0 and len(err) == 1, err
    assert "Traceback" not in err[0]
    return err[0]


def test_malformed_yaml_config(tmp_path, good_bag, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("matching:\n  top_k: [1, 2\n  b: {")
    line = _replay_error(capsys, str(good_bag), "--config", str(bad))
    assert "bad.yaml: malformed YAML (line" in line


def test_random_bytes_as_a_bag(tmp_path, capsys):
    bag = tmp_path / "random.bag"
    bag.write_bytes(bytes(range(256)) * 8)
    assert "not a ROS 1 bag" in _replay_error(capsys, str(bag))


def test_folder_with_a_garbage_mcap_names_the_folder(tmp_path, capsys):
    folder = tmp_path / "garbage"
    folder.mkdir()
    (folder / "x.mcap").write_bytes(b"\xdd" * 3000)
    line = _replay_error(capsys, str(folder))
    assert f"bag folder {folder}" in line and "metadata.yaml" in line and "x.mcap" in line


def test_truncated_mcap_is_read_up_to_the_damage_and_says_how_to_recover(tmp_path, good_bag, capsys):
    """A recording cut off part-way (no MCAP summary or footer): the clouds before the cut are replayed, and one
    error line says so and how to index the file."""
    folder = tmp_path / "truncated"
    shutil.copytree(good_bag, folder)
    mcap = next(folder.glob("*.mcap"))
    whole = len(list(iter_messages(good_bag, "/points")))
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size * 2 // 3])
    read = []
    with pytest.raises(BagCorruptError, match="ends early \\(truncated recording") as exc:
        read.extend(msg for _, msg in iter_messages(folder, "/points"))
    assert 0 < len(read) == exc.value.read < whole and all(msg is not None for msg in read)
    assert bag_info(folder, "/points").count == len(read)
    line = _replay_error(capsys, str(folder), "--out", str(tmp_path / "out"))
    assert line.startswith("error:") and "truncated" in line and "mcap recover" in line and "ros2 bag reindex" in line
    assert f"cover the {len(read)} clouds before it" in line
    # Cut inside the index after the last chunk: no message is lost.
    mcap.write_bytes(next(good_bag.glob("*.mcap")).read_bytes()[:-40])
    read.clear()
    with pytest.raises(BagCorruptError, match="ends after"):
        read.extend(msg for _, msg in iter_messages(folder, "/points"))
    assert len(read) == whole


def test_demo_rejects_an_unknown_sensor_before_simulating(capsys):
    with pytest.raises(SystemExit) as exc:
        cli_main(["demo", "--sensor", "vlp32"])
    out = capsys.readouterr()
    assert exc.value.code == 2 and "simulating" not in out.out and "vlp32" in out.err


def test_replay_summary_hints_ground_truth_and_names_counts(tmp_path, good_bag, capsys):
    assert cli_main(["replay", str(good_bag), "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "--poses /gt reports precision, recall and ATE" in out
    assert "warnings:" not in out


def _cli_error(capsys, *args: str) -> str:
    code = cli_main(list(args))
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    assert "Traceback" not in err[0]
    return err[0]


def test_training_commands_name_a_bad_checkpoint_or_recipe_in_one_line(tmp_path, capsys):
    import torch

    from spherevlad_ros.model import build_model

    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint\n" * 10)
    out = str(tmp_path / "m.pt")
    line = _cli_error(capsys, "export", "--checkpoint", str(garbage), "--output", out)
    assert f"{garbage} is not a readable training checkpoint" in line
    other = tmp_path / "pp.pt"
    torch.save({"model": build_model("spherevlad++", 8).state_dict()}, other)
    line = _cli_error(capsys, "export", "--checkpoint", str(other), "--model", "spherevlad", "--output", out)
    assert "does not hold spherevlad weights" in line and "attention." in line
    line = _cli_error(capsys, "train", "--config", str(tmp_path / "absent.yaml"))
    assert line.startswith("spherevlad train:") and "absent.yaml" in line
    bad = tmp_path / "bad.yaml"
    bad.write_text("train: [1, 2\n")
    assert _cli_error(capsys, "train-default", "--config", str(bad)).startswith("spherevlad train-default:")
