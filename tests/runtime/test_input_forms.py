"""Inputs the API accepts in forms other than a plain native ndarray: masked arrays, ndarray
subclasses, other byte orders, array-likes; and frames in the wrong unit. Real sessions on
the small export."""

from __future__ import annotations

import numpy as np
import pytest

from omniunet_edge.errors import InputError
from omniunet_edge.registration import Registrar
from omniunet_edge.sample import synthetic_scene
from omniunet_edge.segmenter import Segmenter

from ..conftest import SMALL_CALIBRATION, SMALL_SIZE

#: np.matrix frames are fuzzed on purpose (callers still pass them).
pytestmark = pytest.mark.filterwarnings("ignore:the matrix subclass:PendingDeprecationWarning")


@pytest.fixture(scope="module")
def seg(small_onnx) -> Segmenter:
    return Segmenter(small_onnx, device="cpu", calibration=SMALL_CALIBRATION,
                     stream=False)  # unrelated frames, one scene again and again: not a stuck camera


@pytest.fixture(scope="module")
def scene():
    return synthetic_scene(SMALL_CALIBRATION)


@pytest.fixture(scope="module")
def reg_scene(scene):
    reg = Registrar(SMALL_CALIBRATION)
    d = scene.depth.astype(np.float64)
    return np.ascontiguousarray(reg.crop(scene.rgb)), np.ascontiguousarray(reg.crop(d)), reg.register(scene.thermal, d)


def same(a, b):
    assert np.array_equal(a.labels, b.labels) and np.array_equal(a.confidence, b.confidence)
    assert a.flags == b.flags and a.modalities == b.modalities


def mask_of(shape, fraction, seed=0):
    rng = np.random.default_rng(seed)
    return rng.random(shape) < fraction


# -- numpy.ma -----------------------------------------------------------------------------------


@pytest.mark.parametrize("fraction", [0.001, 0.1, 0.5, 0.9])
def test_masked_depth_pixels_are_missing_like_nan(seg, scene, fraction):
    mask = mask_of(scene.depth.shape, fraction)
    masked = np.ma.masked_array(scene.depth.copy(), mask=mask.copy())
    nan = np.where(mask, np.nan, scene.depth)
    a = seg.segment(scene.rgb, masked, scene.thermal)
    same(a, seg.segment(scene.rgb, nan, scene.thermal))
    assert a.flags["depth_frame_nonfinite_pixels"] == int(mask.sum())
    # the caller's array is left as it was
    assert np.array_equal(masked.data, scene.depth) and np.array_equal(masked.mask, mask)


def test_half_masked_depth_channel_spans_zero_to_one(seg, scene):
    """The mask hides far-out values; read as valid they squeeze the channel (the old bug:
    [0, 3.19] instead of [0, 1])."""
    data = scene.depth.astype(np.float64).copy()
    mask = np.zeros(data.shape, bool)
    mask[:, : data.shape[1] // 2] = True
    data[mask] = -7.0  # what a driver leaves under its mask
    norm = seg.prepare(scene.rgb, np.ma.masked_array(data, mask=mask), scene.thermal)
    ch = norm.image[0, 3]
    assert ch.min() == 0.0 and ch.max() == 1.0
    assert norm.flags["depth_frame_nonfinite_pixels"] == int(mask.sum())


def test_masked_registered_depth_counts_exactly(seg, reg_scene):
    rgb, depth, thermal = reg_scene
    mask = mask_of(depth.shape, 0.2, seed=3)
    data = depth.copy()
    data[mask] = 1e6  # absurd values under the mask are not "implausible": they are missing
    norm = seg.prepare(rgb, np.ma.masked_array(data, mask=mask), thermal, registered=True)
    assert norm.flags == {"depth_frame_nonfinite_pixels": int(mask.sum()), "depth_nonfinite_pixels": int(mask.sum())}
    valid = depth[~mask]
    expected = (np.clip(depth, 0, 10) - np.clip(valid, 0, 10).min()) / (np.clip(valid, 0, 10).max() - np.clip(valid, 0, 10).min())
    np.testing.assert_array_equal(norm.image[0, 3][~mask], expected[~mask].astype(np.float32))
    assert np.all(norm.image[0, 3][mask] == 0)


@pytest.mark.parametrize("registered", [False, True])
def test_fully_masked_frames_are_missing(seg, scene, reg_scene, registered):
    rgb, depth, thermal = reg_scene if registered else (scene.rgb, scene.depth, scene.thermal)
    call = seg.segment_registered if registered else seg.segment
    t = call(rgb, depth, np.ma.masked_all(thermal.shape, np.float32))
    assert "thermal" not in t.modalities and t.flags["thermal_frame_nonfinite_pixels"] == thermal.size
    d = call(rgb, np.ma.masked_all(depth.shape, np.float64), thermal)
    assert "depth" not in d.modalities and d.flags["depth_frame_nonfinite_pixels"] == depth.size
    assert np.isfinite(t.confidence).all() and np.isfinite(d.confidence).all()


def test_masked_thermal_pixels_are_missing_like_nan(seg, scene):
    mask = mask_of(scene.thermal.shape, 0.3, seed=1)
    a = seg.segment(scene.rgb, scene.depth, np.ma.masked_array(scene.thermal, mask=mask))
    same(a, seg.segment(scene.rgb, scene.depth, np.where(mask, np.nan, scene.thermal)))
    assert a.flags["thermal_frame_nonfinite_pixels"] == int(mask.sum())


def test_masked_uint16_depth(seg, scene):
    z16 = np.round(scene.depth * 1000).astype(np.uint16)
    mask = mask_of(z16.shape, 0.05, seed=2)
    a = seg.segment(scene.rgb, np.ma.masked_array(z16, mask=mask), scene.thermal)
    same(a, seg.segment(scene.rgb, np.where(mask, np.nan, z16 * 0.001), scene.thermal))
    assert a.flags["depth_frame_nonfinite_pixels"] == int(mask.sum())


def test_masked_arrays_with_nothing_masked_are_plain(seg, scene):
    plain = seg.segment(scene.rgb, scene.depth, scene.thermal)
    for wrap in (np.ma.masked_array, lambda x: np.ma.masked_array(x, mask=np.zeros(x.shape, bool))):
        a = seg.segment(wrap(scene.rgb), wrap(scene.depth), wrap(scene.thermal))
        same(a, plain)
        assert a.flags == {}


@pytest.mark.parametrize("how", ["one pixel", "all"])
def test_masked_rgb_is_refused(seg, scene, how):
    if how == "all":
        rgb = np.ma.masked_all(scene.rgb.shape, np.uint8)  # numpy's MaskError before
    else:
        mask = np.zeros(scene.rgb.shape, bool)
        mask[3, 4, 1] = True
        rgb = np.ma.masked_array(scene.rgb, mask=mask)
    with pytest.raises(InputError, match="RGB frame is a masked array") as err:
        seg.segment(rgb, scene.depth, scene.thermal)
    assert "\n" not in str(err.value)
    assert seg.segment(scene.rgb, scene.depth, scene.thermal).flags == {}


def test_masked_tensor(seg):
    image = np.full((1, 5, *SMALL_SIZE), 0.5, np.float32)
    same(seg.segment_tensor(np.ma.masked_array(image)), seg.segment_tensor(image))
    with pytest.raises(InputError, match="masked"):
        seg.segment_tensor(np.ma.masked_array(image, mask=image > 0))


# -- ndarray subclasses, array-likes -----------------------------------------------------------


class Tagged(np.ndarray):
    """A subclass that breaks arithmetic: every operation on it raises."""

    def __array_ufunc__(self, *args, **kwargs):
        raise RuntimeError("Tagged arrays do no arithmetic")


def test_matrix_frames_are_plain_arrays(seg, scene, reg_scene):
    plain = seg.segment(scene.rgb, scene.depth, scene.thermal)
    same(seg.segment(scene.rgb, np.matrix(scene.depth), np.matrix(scene.thermal)), plain)
    rgb, depth, thermal = reg_scene
    same(seg.segment_registered(rgb, np.matrix(depth), np.matrix(thermal)), seg.segment_registered(rgb, depth, thermal))
    z16 = np.round(scene.depth * 1000).astype(np.uint16)
    same(seg.segment(scene.rgb, np.matrix(z16), scene.thermal), seg.segment(scene.rgb, z16, scene.thermal))


def test_other_subclasses_are_plain_arrays(seg, scene, tmp_path):
    plain = seg.segment(scene.rgb, scene.depth, scene.thermal)
    same(seg.segment(scene.rgb.view(Tagged), scene.depth.view(Tagged), scene.thermal.view(Tagged)), plain)
    mm = np.memmap(tmp_path / "depth.bin", dtype=scene.depth.dtype, mode="w+", shape=scene.depth.shape)
    mm[:] = scene.depth
    same(seg.segment(scene.rgb, mm, scene.thermal), plain)
    t = seg.segment_tensor(np.full((1, 5, *SMALL_SIZE), 0.25, np.float32).view(Tagged))
    assert t.usable


@pytest.mark.parametrize("form", ["list", "tuple", "memoryview", "bytes", "scalar"])
@pytest.mark.parametrize("which", ["rgb", "depth", "thermal"])
def test_array_likes_are_refused(seg, scene, form, which):
    frames = {"rgb": scene.rgb, "depth": scene.depth, "thermal": scene.thermal}
    x = frames[which]
    frames[which] = {"list": x.tolist, "tuple": lambda: tuple(map(tuple, x.reshape(x.shape[0], -1))),
                     "memoryview": lambda: memoryview(x), "bytes": x.tobytes, "scalar": lambda: 3.0}[form]()
    with pytest.raises(InputError, match="got") as err:
        seg.segment(**frames)
    assert "\n" not in str(err.value)


# -- byte order --------------------------------------------------------------------------------


@pytest.mark.parametrize("registered", [False, True])
def test_big_endian_uint16_depth_gives_the_same_map(seg, scene, reg_scene, registered):
    rgb, depth, thermal = reg_scene if registered else (scene.rgb, scene.depth, scene.thermal)
    call = seg.segment_registered if registered else seg.segment
    z16 = np.round(depth * 1000).astype(np.uint16)
    native = call(rgb, z16, thermal)
    for layout in (z16.astype(">u2"), z16.astype("<u2"), np.asfortranarray(z16.astype(">u2")),
                   z16.astype(">u2")[:, ::-1][:, ::-1]):
        same(call(rgb, layout, thermal), native)
    assert native.flags == {}


def test_big_endian_floats_give_the_same_map(seg, scene):
    plain = seg.segment(scene.rgb, scene.depth, scene.thermal)
    same(seg.segment(scene.rgb, scene.depth.astype(">f4"), scene.thermal.astype(">f4")), plain)
    same(seg.segment(scene.rgb, scene.depth.astype(">f8"), scene.thermal.astype(">f8")), plain)
    image = np.random.default_rng(0).random((1, 5, *SMALL_SIZE), dtype=np.float32)
    same(seg.segment_tensor(image.astype(">f4")), seg.segment_tensor(image))


def test_other_integer_depth_is_still_refused(seg, scene):
    for dtype in (">i2", "<i2", "u4", "u1", ">u4"):
        with pytest.raises(InputError, match="float or uint16"):
            seg.segment(scene.rgb, scene.depth.astype(dtype), scene.thermal)
    with pytest.raises(InputError, match="float"):
        seg.segment(scene.rgb, scene.depth, scene.thermal.astype(">u2"))


# -- units -------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_sample_and_normal_frames_are_not_flagged(seg, scene, seed):
    s = synthetic_scene(SMALL_CALIBRATION, seed=seed)
    assert seg.segment(s.rgb, s.depth, s.thermal).flags == {}
    reg = Registrar(SMALL_CALIBRATION)
    d = s.depth.astype(np.float64)
    assert seg.segment_registered(np.ascontiguousarray(reg.crop(s.rgb)), reg.crop(d), reg.register(s.thermal, d)).flags == {}
    z16 = np.round(s.depth * 1000).astype(np.uint16)
    assert seg.segment(s.rgb, z16, s.thermal).flags == {}


@pytest.mark.parametrize("celsius", [
    lambda t: t + 40.0,  # a hot desert afternoon, 45..70 C
    lambda t: t - 80.0,  # a Martian morning in Celsius, about -75 C
    lambda t: np.where(np.arange(t.size).reshape(t.shape) % 97 == 0, 600.0, t),  # hot spots (exhaust)
    lambda t: t * 5.0,  # 0..160 C
])
def test_plausible_celsius_is_not_kelvin(seg, scene, celsius):
    r = seg.segment(scene.rgb, scene.depth, celsius(scene.thermal.astype(np.float64)))
    assert "thermal_likely_kelvin" not in r.flags


@pytest.mark.parametrize("kelvin", [
    lambda t: t + 273.15,  # the scene in Kelvin
    lambda t: (t - 80.0) + 273.15,  # Mars, about 200 K
    lambda t: np.where(np.arange(t.size).reshape(t.shape) % 301 == 0, 0.0, t + 273.15),  # dead pixels 0
    lambda t: np.where(np.arange(t.size).reshape(t.shape) % 53 == 0, np.nan, t + 273.15),  # NaN pixels
])
def test_kelvin_thermal_is_flagged(seg, scene, kelvin):
    r = seg.segment(scene.rgb, scene.depth, kelvin(scene.thermal.astype(np.float64)))
    assert r.flags["thermal_likely_kelvin"] == 1 and np.isfinite(r.confidence).all()


def test_kelvin_with_realsense_depth_holes(seg, scene):
    """0 depth (holes) and Kelvin thermal: the clamped thermal channel is the hole mask;
    the frame is flagged."""
    depth = scene.depth.copy()
    depth[::3, ::2] = 0.0
    r = seg.segment(scene.rgb, depth, scene.thermal + np.float32(273.15))
    assert r.flags.get("thermal_likely_kelvin") == 1
    reg = Registrar(SMALL_CALIBRATION)
    d = depth.astype(np.float64)
    registered = reg.register(scene.thermal + np.float32(273.15), d)  # 0 where out of view
    assert (registered == 0).any()
    r2 = seg.segment_registered(np.ascontiguousarray(reg.crop(scene.rgb)), reg.crop(d), registered)
    assert r2.flags.get("thermal_likely_kelvin") == 1


@pytest.mark.parametrize("depth", [
    lambda d: d * 1000.0,  # float millimetres
    lambda d: (d * 1000.0).astype(np.float32),
    lambda d: np.where(np.arange(d.size).reshape(d.shape) % 7 == 0, np.nan, d * 1000.0),
])
def test_millimetre_depth_is_flagged(seg, scene, depth):
    r = seg.segment(scene.rgb, depth(scene.depth.astype(np.float64)), scene.thermal)
    assert r.flags["depth_likely_millimetres"] == 1


def test_uint16_millimetres_with_a_metre_scale_are_flagged(small_onnx, scene):
    z16 = np.round(scene.depth * 1000).astype(np.uint16)
    wrong = Segmenter(small_onnx, device="cpu", calibration=SMALL_CALIBRATION, depth_scale=1.0)
    assert wrong.segment(scene.rgb, z16, scene.thermal).flags["depth_likely_millimetres"] == 1


@pytest.mark.parametrize("metres", [
    lambda d: d * 5.0,  # up to about 60 m
    lambda d: np.where(np.arange(d.size).reshape(d.shape) % 11 == 0, 5000.0, d),  # a few absurd pixels
])
def test_metre_depth_is_not_millimetres(seg, scene, metres):
    r = seg.segment(scene.rgb, metres(scene.depth.astype(np.float64)), scene.thermal)
    assert "depth_likely_millimetres" not in r.flags
