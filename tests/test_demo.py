"""`fluorokin demo` end to end, as a user runs it (needs the cached bone population)."""

import re

import pytest

from viewer.cli import main


@pytest.mark.network
def test_demo_builds_the_study_and_the_true_contours_meet_the_image_edges(tmp_path, capsys):
    assert main(["demo", "--terminal", "--out", str(tmp_path), "--frames", "4"]) == 0
    out = capsys.readouterr().out
    medians = {bone: float(v) for bone, v in re.findall(r"(femur|tibia)\s+median ([0-9.]+)", out)}
    assert set(medians) == {"femur", "tibia"}
    # the projected true contours sit on the detected edges (attenuated edges: about a pixel inside)
    assert all(v < 2.0 for v in medians.values()), medians
    assert len(list((tmp_path / "overlays").glob("*.png"))) == 4
    assert (tmp_path / "study" / "truth.json").is_file()


def test_demo_refuses_a_one_frame_sequence(tmp_path, capsys):
    assert main(["demo", "--terminal", "--out", str(tmp_path), "--frames", "1"]) == 2
    assert "--frames must be at least 2" in capsys.readouterr().err
