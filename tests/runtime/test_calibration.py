"""Rig files fail closed: strict JSON types, physical bounds, a proper rotation, only the
known fields, and a regular, small file; each refusal one line naming the field. The same
rules hold for a Calibration built in code."""

from __future__ import annotations

import json
import math
import os
import threading

import numpy as np
import pytest

from omniunet_edge import calibration as calmod
from omniunet_edge.calibration import MARTA, Calibration, Intrinsics
from omniunet_edge.errors import CalibrationError, OmniUnetError
from omniunet_edge.sample import SMALL_RIG


def refused(fn, *args, match: str, **kwargs) -> str:
    with pytest.raises(CalibrationError, match=match) as err:
        fn(*args, **kwargs)
    msg = str(err.value)
    assert "\n" not in msg and len(msg) < 600, msg
    assert isinstance(err.value, OmniUnetError) and isinstance(err.value, ValueError)
    return msg


def rig_file(tmp_path, edit=None, name="rig.json"):
    d = SMALL_RIG.to_dict()
    if edit:
        edit(d)
    path = tmp_path / name
    path.write_text(json.dumps(d))
    return path


def test_defaults_are_valid_and_round_trip(tmp_path):
    for rig in (MARTA, SMALL_RIG):
        path = tmp_path / "rig.json"
        rig.save(path)
        back = Calibration.load(path)
        assert back == rig and back.to_dict() == rig.to_dict()
        assert Calibration.from_dict(json.loads(path.read_text())) == rig
    # save is atomic: no temporary file is left beside it.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rig.json"]


def test_integers_given_as_json_ints_for_floats_are_fine(tmp_path):
    path = rig_file(tmp_path, lambda d: d["depth"].update(fx=114, cx=82))
    cal = Calibration.load(path)
    assert cal.depth.fx == 114.0 and isinstance(cal.depth.fx, float)


# -- the hostile rig files of the brief and their neighbours ----------------------------

FILE_CASES = {
    # rotation
    "rotation NaN": (lambda d: d.update(rotation=[[float("nan"), 0, 0], [0, 1, 0], [0, 0, 1]]),
                     r"rotation\[0\]\[0\] must be a finite number"),
    "rotation inf": (lambda d: d.update(rotation=[[1, 0, 0], [0, float("inf"), 0], [0, 0, 1]]),
                     r"rotation\[1\]\[1\] must be a finite number"),
    "rotation reflection": (lambda d: d.update(rotation=[[-1, 0, 0], [0, 1, 0], [0, 0, 1]]), r"reflection \(det = -1\)"),
    "rotation swaps two axes": (lambda d: d.update(rotation=[[0, 1, 0], [1, 0, 0], [0, 0, 1]]), "reflection"),
    "rotation point mirror": (lambda d: d.update(rotation=[[-1, 0, 0], [0, -1, 0], [0, 0, -1]]), "reflection"),
    "rotation scaled": (lambda d: d.update(rotation=[[2, 0, 0], [0, 2, 0], [0, 0, 2]]), "not orthonormal"),
    "rotation zero": (lambda d: d.update(rotation=[[0, 0, 0], [0, 0, 0], [0, 0, 0]]), "not orthonormal"),
    "rotation string entry": (lambda d: d.update(rotation=[[1, "0", 0], [0, 1, 0], [0, 0, 1]]),
                              r"rotation\[0\]\[1\] must be a finite number"),
    "rotation bool entry": (lambda d: d.update(rotation=[[True, 0, 0], [0, 1, 0], [0, 0, 1]]),
                            r"rotation\[0\]\[0\] must be a finite number"),
    "rotation 2x2": (lambda d: d.update(rotation=[[1, 0], [0, 1]]), "rotation must be a 3x3"),
    "rotation flat": (lambda d: d.update(rotation=[1, 0, 0, 0, 1, 0, 0, 0, 1]), "rotation must be a 3x3"),
    "rotation null": (lambda d: d.update(rotation=None), "rotation must be a 3x3"),
    # translation
    "translation 1e308": (lambda d: d.update(translation_m=[1e308, 0, 0]), "at most 10 m"),
    "translation 11 m": (lambda d: d.update(translation_m=[0, 0, 11.0]), "at most 10 m"),
    "translation 8+8 m": (lambda d: d.update(translation_m=[8.0, 8.0, 0]), "at most 10 m"),
    "translation inf": (lambda d: d.update(translation_m=[0, float("inf"), 0]), "translation must be 3 finite"),
    "translation string": (lambda d: d.update(translation_m=["0.1", 0, 0]), r"translation_m\[0\]"),
    "translation bool": (lambda d: d.update(translation_m=[0, 0, False]), r"translation_m\[2\]"),
    "translation two numbers": (lambda d: d.update(translation_m=[0, 0]), "translation_m must be a list of 3"),
    "translation a number": (lambda d: d.update(translation_m=0.03), "translation_m must be a list of 3"),
    # intrinsics
    "fx 1e-320": (lambda d: d["depth"].update(fx=1e-320), r"focal lengths must be positive.*depth\.fx=1e-320"),
    "fx 0.5": (lambda d: d["thermal"].update(fx=0.5), r"thermal\.fx=0\.5"),
    "fy 1e6": (lambda d: d["depth"].update(fy=1e6), r"depth\.fy=1000000"),
    "fx huge int": (lambda d: d["depth"].update(fx=10 ** 400), r"depth\.fx must be a finite number"),
    "fx null": (lambda d: d["depth"].update(fx=None), r"depth\.fx must be a finite number"),
    "fx list": (lambda d: d["depth"].update(fx=[114.0]), r"depth\.fx must be a finite number"),
    "cx far outside": (lambda d: d["depth"].update(cx=1e6), r"depth\.cx must lie within -160\.\.320"),
    "cy negative far": (lambda d: d["thermal"].update(cy=-1000.0), r"thermal\.cy must lie within -60\.\.120"),
    "thermal width 1e30": (lambda d: d["thermal"].update(width=1e30), r"thermal\.width=1e\+30"),
    "width float": (lambda d: d["depth"].update(width=160.0), r"depth\.width=160\.0"),
    "width string": (lambda d: d["depth"].update(width="160"), r"depth\.width='160'"),
    "height bool": (lambda d: d["thermal"].update(height=True), r"thermal\.height=True"),
    "width 16385": (lambda d: d["thermal"].update(width=16385), r"1\.\.16384 px"),
    "height negative": (lambda d: d["depth"].update(height=-72), r"depth\.height=-72"),
    # crop
    "crop [true, 105]": (lambda d: d.update(crop_columns=[True, 105]), r"crop_columns\[0\] must be an integer.*bool"),
    "crop strings": (lambda d: d.update(crop_columns=["28", "132"]), r"crop_columns\[0\] must be an integer.*str"),
    "crop floats": (lambda d: d.update(crop_columns=[28.9, 132.2]), r"crop_columns\[0\] must be an integer.*28\.9"),
    "crop integral floats": (lambda d: d.update(crop_columns=[28, 132.0]), r"crop_columns\[1\] must be an integer"),
    "crop three numbers": (lambda d: d.update(crop_columns=[28, 100, 132]), "crop_columns must be a list of 2"),
    "crop empty": (lambda d: d.update(crop_columns=[]), "crop_columns must be a list of 2"),
    "crop equal": (lambda d: d.update(crop_columns=[50, 50]), "crop columns must satisfy"),
    "crop past the width": (lambda d: d.update(crop_columns=[0, 161]), r"<= 160 \(the depth width\)"),
    # structure
    "unknown top-level key": (lambda d: d.update(rotaton=[[1, 0, 0], [0, 1, 0], [0, 0, 1]]), "unknown field 'rotaton'"),
    "unknown camera key": (lambda d: d["thermal"].update(k1=0.1), "unknown field 'k1' in thermal"),
    "camera a string": (lambda d: d.update(thermal="optris"), "thermal must be an object"),
    "missing width": (lambda d: d["thermal"].pop("width"), "missing field 'width' in thermal"),
    "missing translation": (lambda d: d.pop("translation_m"), "missing field 'translation_m'"),
}


@pytest.mark.parametrize("case", list(FILE_CASES))
def test_hostile_rig_file(tmp_path, case):
    edit, match = FILE_CASES[case]
    path = rig_file(tmp_path, edit)
    msg = refused(Calibration.load, path, match=match)
    assert str(path) in msg  # the file is named
    # from_dict applies the same rules (without the path).
    refused(Calibration.from_dict, json.loads(path.read_text()), match=match)


def test_rotation_left_out_is_identity_and_a_proper_rotation_is_kept(tmp_path):
    assert Calibration.load(rig_file(tmp_path, lambda d: d.pop("rotation"))).rotation == calmod.IDENTITY
    a = math.radians(3.0)
    rot = [[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]]
    cal = Calibration.load(rig_file(tmp_path, lambda d: d.update(rotation=rot)))
    assert cal.has_rotation and cal.rotation == tuple(tuple(r) for r in rot)


def test_duplicate_key_is_refused(tmp_path):
    text = json.dumps(SMALL_RIG.to_dict())
    path = tmp_path / "dup.json"
    path.write_text(text[:-1] + ', "crop_columns": [0, 104]}')
    refused(Calibration.load, path, match="field 'crop_columns' appears twice")


def test_nan_and_infinity_literals_name_the_field(tmp_path):
    path = tmp_path / "nan.json"
    path.write_text(json.dumps(SMALL_RIG.to_dict()).replace('"fx": 114.005', '"fx": NaN'))
    refused(Calibration.load, path, match=r"depth\.fx must be a finite number, got nan")


# -- the file itself -------------------------------------------------------------------


def test_symlink_to_dev_zero_is_refused_without_reading(tmp_path):
    link = tmp_path / "zero.json"
    link.symlink_to("/dev/zero")
    refused(Calibration.load, link, match=r"not a regular file \(a device\)")


def test_fifo_is_refused_without_blocking(tmp_path):
    fifo = tmp_path / "rig.json"
    os.mkfifo(fifo)
    box = {}

    def load():
        try:
            Calibration.load(fifo)
        except CalibrationError as exc:
            box["msg"] = str(exc)

    t = threading.Thread(target=load, daemon=True)
    t.start()
    t.join(10)
    if t.is_alive():  # unblock the reader so the test process can end
        with open(fifo, "w"):
            pass
        pytest.fail("Calibration.load blocked on a FIFO")
    assert "not a regular file (a FIFO)" in box["msg"]


def test_directory_and_oversized_file(tmp_path):
    (tmp_path / "dir.json").mkdir()
    refused(Calibration.load, tmp_path / "dir.json", match=r"not a regular file \(a directory\)")
    big = tmp_path / "big.json"
    d = SMALL_RIG.to_dict()
    big.write_text(json.dumps(d) + " " * calmod.MAX_FILE_BYTES)
    refused(Calibration.load, big, match=f"at most {calmod.MAX_FILE_BYTES} are read")
    # Exactly at the cap still loads (whitespace is valid JSON).
    exact = tmp_path / "exact.json"
    text = json.dumps(d)
    exact.write_text(text + " " * (calmod.MAX_FILE_BYTES - len(text)))
    assert Calibration.load(exact) == SMALL_RIG


def test_unreadable_permissions(tmp_path):
    path = rig_file(tmp_path)
    path.chmod(0)
    try:
        if os.access(path, os.R_OK):  # root reads anything
            pytest.skip("running as root")
        refused(Calibration.load, path, match="cannot read calibration .*Permission denied")
    finally:
        path.chmod(0o644)


def test_bom_and_truncated_json(tmp_path):
    path = tmp_path / "bom.json"
    path.write_bytes(b"\xef\xbb\xbf" + json.dumps(SMALL_RIG.to_dict()).encode())
    refused(Calibration.load, path, match="cannot read calibration")
    cut = tmp_path / "cut.json"
    cut.write_text(json.dumps(SMALL_RIG.to_dict())[:40])
    refused(Calibration.load, cut, match="cannot read calibration")


# -- the same rules in code ------------------------------------------------------------

D, T = SMALL_RIG.depth, SMALL_RIG.thermal


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(rotation=((float("nan"), 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))), r"rotation\[0\]\[0\]"),
        (dict(rotation=((-1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))), "reflection"),
        (dict(rotation=-np.eye(3)), "reflection"),
        (dict(rotation=((1.0, 0.0), (0.0, 1.0))), "rotation must be 3x3"),
        (dict(translation=(1e308, 0.0, 0.0)), "at most 10 m"),
        (dict(translation=(0.0, 0.0)), "translation"),
        (dict(translation=(0.0, "0", 0.0)), r"translation_m\[1\]"),
        (dict(depth=Intrinsics(1e-320, D.fy, D.cx, D.cy, D.width, D.height)), r"depth\.fx=1e-320"),
        (dict(thermal=Intrinsics(T.fx, T.fy, T.cx, T.cy, 1e30, T.height)), r"thermal\.width=1e\+30"),
        (dict(thermal=Intrinsics(T.fx, T.fy, T.cx, T.cy, np.float64(80.0), T.height)), r"thermal\.width"),
        (dict(thermal=Intrinsics(T.fx, T.fy, T.cx, T.cy, np.True_, T.height)), r"thermal\.width"),
        (dict(crop=(True, 105)), r"crop_columns\[0\] must be an integer"),
        (dict(crop=("28", "132")), r"crop_columns\[0\] must be an integer"),
        (dict(crop=(28.9, 132.2)), r"crop_columns\[0\] must be an integer"),
        (dict(crop=(28,)), "crop columns .* must be 2 integers"),
        (dict(crop=None), "crop columns .* must be 2 integers"),
        (dict(depth={"fx": 1.0}), "depth must be an Intrinsics"),
    ],
)
def test_same_rules_in_code(kwargs, match):
    base = dict(depth=D, thermal=T, rotation=SMALL_RIG.rotation, translation=SMALL_RIG.translation, crop=SMALL_RIG.crop)
    refused(Calibration, **{**base, **kwargs}, match=match)


def test_numpy_values_in_code_are_normalised():
    cal = Calibration(
        depth=Intrinsics(np.float32(114.0), 113.7925, 82.58875, 46.21875, np.int64(160), 72),
        thermal=T,
        rotation=np.eye(3),
        translation=np.array([-0.029, -0.0472, 0.0180]),
        crop=(np.int32(28), np.int64(132)),
    )
    assert cal.crop == (28, 132) and type(cal.crop[0]) is int and type(cal.depth.width) is int
    assert cal.rotation == calmod.IDENTITY and not cal.has_rotation
    assert type(cal.translation[0]) is float and type(cal.depth.fx) is float
    json.dumps(cal.to_dict())  # plain JSON types
    assert Calibration.from_dict(json.loads(json.dumps(cal.to_dict()))) == cal


def test_bounds_are_stated_in_the_module():
    assert calmod.FOCAL_PX == (1.0, 1e5) and calmod.IMAGE_SIZE == (1, 16384)
    assert calmod.MAX_TRANSLATION_M == 10.0 and calmod.MAX_FILE_BYTES == 1 << 20
    for name in ("FOCAL_PX", "IMAGE_SIZE", "MAX_TRANSLATION_M", "ROTATION_TOLERANCE", "MAX_FILE_BYTES",
                 "PRINCIPAL_MARGIN"):
        assert name in calmod.__doc__
