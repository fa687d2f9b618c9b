"""Calibration, image and pose files: round trips, the real files, and clear errors for bad ones."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from recon.camera import Camera, jointtrack_camera
from recon.pose import Pose
from sessions.calibration import (
    CalibrationFileError, calibration_info, detect_calibration_format, read_calibration, read_jt_intcalib,
    write_jt_intcalib, write_mayacam,
)
from sessions.images import ImageFileError, read_image, read_image_stack, write_image
from sessions.pose_files import PoseFileError, read_jts, read_jts_rows, read_tra, write_jts, write_tra

# -- calibration -------------------------------------------------------------------


@given(
    st.floats(500, 2000), st.floats(-5, 5), st.floats(-5, 5), st.floats(0.1, 1.0),
    st.integers(16, 2048), st.integers(16, 2048),
)
@settings(max_examples=25, deadline=None)
def test_jt_intcalib_round_trip(tmp_path_factory, pd, ppx, ppy, pitch, w, h):
    path = tmp_path_factory.mktemp("cal") / "jt.txt"
    cam = jointtrack_camera(pd, pitch, w, h, principal_point_mm=(ppx, ppy))
    write_jt_intcalib(path, cam)
    assert detect_calibration_format(path) == "jt_intcalib"
    back = read_calibration(path, image_size=(w, h))
    np.testing.assert_allclose(back.K, cam.K, rtol=1e-12, atol=1e-9)
    np.testing.assert_array_equal(back.world_to_camera, cam.world_to_camera)
    assert back.pixel_pitch_mm == pytest.approx(pitch)


@given(
    st.floats(1000, 6000), st.floats(100, 900), st.floats(100, 900),
    st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1),
    st.lists(st.floats(-2000, 2000), min_size=3, max_size=3),
)
@settings(max_examples=25, deadline=None)
def test_mayacam_round_trip(tmp_path_factory, f, cx, cy, q, t):
    path = tmp_path_factory.mktemp("cal") / "cam.txt"
    cam = Camera(1024, 768, f, f * 1.003, cx, cy, world_to_camera=Pose.from_quaternion(q, t).matrix)
    write_mayacam(path, cam)
    assert detect_calibration_format(path) == "mayacam"
    back = read_calibration(path)
    np.testing.assert_allclose(back.K, cam.K, rtol=1e-12)
    np.testing.assert_allclose(back.world_to_camera, cam.world_to_camera, atol=1e-12)
    assert back.image_size == (1024, 768)


@pytest.mark.realdata
def test_real_calibrations_read(shared_data):
    kneel = shared_data / "jointtrack-kneel1" / "calibration.txt"
    info = calibration_info(kneel)
    assert info["principal_distance_mm"] == 1198 and info["pixel_pitch_mm"] == 0.373
    cam1 = read_calibration(shared_data / "jointtrack-subject0-biplane" / "calibration" / "Camcal1.txt")
    assert cam1.image_size == (1024, 1024)
    assert cam1.fx == pytest.approx(4576.77643523)
    # the X-ray source sits ~1.4 m from the calibration origin
    assert 1000 < np.linalg.norm(cam1.source_position_mm) < 2000


def _write(tmp_path, text, name="cal.txt"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    "text, message",
    [
        ("JT_INTCALIB\n1198\n0\n0\n", "missing pixel pitch"),
        ("JT_INTCALIB\n1198\n0\n", "missing principal point y"),
        ("JT_INTCALIB\nabc\n0\n0\n0.373\n", "principal distance .* not a number"),
        ("JT_INTCALIB\nnan\n0\n0\n0.373\n", "principal distance .* finite"),
        ("JT_INTCALIB\n-1198\n0\n0\n0.373\n", "principal distance .* positive"),
        ("JT_INTCALIB\n1198\n0\n0\n0\n", "pixel pitch .* positive"),
        ("JT_INTCALIB\n1198\n0\nx\n0.373\n", "principal point y .* not a number"),
        ("hello world\n", "not a calibration file"),
        ("image size\n1024,1024\n\ncamera matrix\n1,0,0\n0,1,0\n0,0,1\n\nrotation\n1,0,0\n0,1,0\n0,0,1\n", "translation"),
        ("image size\n1024\n\ncamera matrix\n1,0,0\n0,1,0\n0,0,1\n", "image size"),
        ("image size\n1024,1024\n\ncamera matrix\n-5,0,0\n0,5,0\n0,0,1\n\nrotation\n1,0,0\n0,1,0\n0,0,1\n\ntranslation\n0\n0\n0\n", "focal lengths must be positive"),
        ("image size\n1024,1024\n\ncamera matrix\n5,0,0\n0,5,0\n0,0,1\n\nrotation\n2,0,0\n0,1,0\n0,0,1\n\ntranslation\n0\n0\n0\n", "proper rotation"),
    ],
)
def test_bad_calibrations_name_file_and_field(tmp_path, text, message):
    path = _write(tmp_path, text)
    with pytest.raises(CalibrationFileError, match=message) as info:
        read_calibration(path, image_size=(1024, 1024))
    assert str(path) in str(info.value)


def test_jt_intcalib_needs_an_image_size(tmp_path):
    path = _write(tmp_path, "JT_INTCALIB\n1198\n0\n0\n0.373\n")
    with pytest.raises(CalibrationFileError, match="no image size"):
        read_calibration(path)
    assert read_jt_intcalib(path).pixel_pitch_mm == 0.373


def test_calibration_binary_and_missing_files(tmp_path):
    p = tmp_path / "x.txt"
    p.write_bytes(b"\xff\xfe\x00\x81garbage")
    with pytest.raises(CalibrationFileError, match="not a"):
        read_calibration(p)
    with pytest.raises(CalibrationFileError, match="not found"):
        read_calibration(tmp_path / "nope.txt")


def test_mayacam_size_mismatch_is_reported(tmp_path):
    path = tmp_path / "c.txt"
    write_mayacam(path, Camera(640, 480, 800, 800, 320, 240))
    with pytest.raises(CalibrationFileError, match="640x480 images, but the frame is 1024x1024"):
        read_calibration(path, image_size=(1024, 1024))


# -- images ------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".tif", ".png"])
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_image_round_trip(tmp_path, suffix, dtype):
    rng = np.random.default_rng(0)
    image = rng.integers(0, np.iinfo(dtype).max, size=(37, 53), dtype=dtype)
    path = write_image(tmp_path / f"frame{suffix}", image)
    back = read_image(path)
    assert back.dtype == dtype
    np.testing.assert_array_equal(back, image)


def test_multipage_tiff_reads_as_a_stack(tmp_path):
    import tifffile

    stack = np.arange(3 * 8 * 9, dtype=np.uint16).reshape(3, 8, 9)
    tifffile.imwrite(tmp_path / "s.tif", stack, photometric="minisblack")
    np.testing.assert_array_equal(read_image_stack(tmp_path / "s.tif"), stack)
    with pytest.raises(ImageFileError, match="3 frames"):
        read_image(tmp_path / "s.tif")


@pytest.mark.parametrize("suffix", [".tif", ".png"])
def test_truncated_and_garbage_images_are_clear_errors(tmp_path, suffix):
    path = write_image(tmp_path / f"f{suffix}", np.full((200, 300), 7, np.uint8))
    data = path.read_bytes()
    truncated = tmp_path / f"truncated{suffix}"
    truncated.write_bytes(data[: len(data) // 3])
    with pytest.raises(ImageFileError, match="truncated") as info:
        read_image(truncated)
    assert "truncated" + suffix in str(info.value)
    garbage = tmp_path / f"garbage{suffix}"
    garbage.write_bytes(b"not an image at all")
    with pytest.raises(ImageFileError, match="unreadable"):
        read_image(garbage)
    with pytest.raises(ImageFileError, match="not found"):
        read_image(tmp_path / f"missing{suffix}")
    with pytest.raises(ImageFileError, match="unsupported"):
        read_image(_write(tmp_path, "x", "frame.gif"))


# -- poses -------------------------------------------------------------------------

pose_lists = st.lists(
    st.tuples(
        st.floats(-200, 200), st.floats(-200, 200), st.floats(-1500, -500),
        st.floats(-179, 179), st.floats(-80, 80), st.floats(-179, 179),
    ),
    min_size=1, max_size=6,
)


@given(pose_lists)
@settings(max_examples=25, deadline=None)
def test_jts_round_trip(tmp_path_factory, rows):
    path = tmp_path_factory.mktemp("p") / "bone.jts"
    poses = [Pose.from_jt_euler312(*r) for r in rows]
    write_jts(path, poses)
    back = read_jts(path)
    assert len(back) == len(poses)
    for a, b in zip(poses, back):
        assert a.allclose(b, atol_mm=1e-6, atol_deg=1e-5)


@given(pose_lists)
@settings(max_examples=25, deadline=None)
def test_tra_round_trip_with_untracked_frames(tmp_path_factory, rows):
    path = tmp_path_factory.mktemp("p") / "bones.tra"
    frames = [[Pose.from_jt_euler312(*r), None if i % 2 else Pose.from_jt_euler312(*r)] for i, r in enumerate(rows)]
    write_tra(path, frames)
    back = read_tra(path, n_bones=2)
    for fa, fb in zip(frames, back):
        for a, b in zip(fa, fb):
            assert (a is None and b is None) or a.allclose(b, 1e-9, 1e-7)


@pytest.mark.realdata
def test_real_jts_and_jtak_read(shared_data):
    fem = read_jts(shared_data / "jointtrack-kneel1" / "poses" / "fem.jts")
    assert len(fem) == 2
    np.testing.assert_allclose(fem[0].as_jt_euler312(), [18.52191, 19.69514, -1027.713, -26.69708, -7.419319, -0.2587041], atol=1e-6)
    rows = read_jts_rows(shared_data / "jointtrack-subject0-biplane" / "poses" / "cam1_tib.jtak")
    assert rows.shape[1] == 6 and len(rows) > 100


@pytest.mark.parametrize(
    "text, message",
    [
        ("JT_EULER_312\nheader\n1,2,3,4,5\n", "line 3 has 5 values"),
        ("JT_EULER_312\nheader\n1,2,3,4,5,x\n", "line 3 holds a value that is not a number"),
        ("JT_EULER_312\nheader\n1,2,3,4,5,nan\n", "NaN"),
        ("SOMETHING\n", "expected a JT_EULER_312"),
    ],
)
def test_bad_jts_files(tmp_path, text, message):
    with pytest.raises(PoseFileError, match=message):
        read_jts(_write(tmp_path, text, "p.jts"))


def test_bad_tra_files(tmp_path):
    with pytest.raises(PoseFileError, match="multiple of 16"):
        read_tra(_write(tmp_path, "1,2,3\n", "p.tra"))
    with pytest.raises(PoseFileError, match="line 1, bone 0"):
        read_tra(_write(tmp_path, ",".join(["2"] * 16) + "\n", "p.tra"))
