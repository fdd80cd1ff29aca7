"""Fuzzing ``Segmenter`` with hypothesis: generated bad frames through the raw and the
registered entry points.

Properties, for every generated frame:

* the call returns a result or raises InputError, nothing else;
* a result has the model's shape and dtypes, and no NaN in confidence or cost map;
* every degraded input is flagged (exact pixel counts where the fault is per pixel), and a
  sensor that is flagged missing is not among the modalities used;
* a clean frame (layout changes only: non-contiguous, read-only, other float width, other
  byte order, a masked array with nothing masked, an ndarray subclass) gives the same map as
  the plain frame;
* a masked pixel is a missing one (counted exactly as NaN is), a masked RGB pixel is refused,
  and frames in another unit (Kelvin, millimetres) are flagged;
* afterwards the same Segmenter still gives the reference map for a good frame.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from omniunet_edge.errors import InputError
from omniunet_edge.registration import Registrar
from omniunet_edge.sample import synthetic_scene
from omniunet_edge.segmenter import Segmenter

from ..conftest import SMALL_CALIBRATION, SMALL_SIZE
from .conftest import log_event

#: np.matrix frames are fuzzed on purpose (callers still pass them).
pytestmark = pytest.mark.filterwarnings("ignore:the matrix subclass:PendingDeprecationWarning")

# Faults per sensor. Each maps to what must come of it: "reject" (InputError), a set of
# flags that must be present, or "clean" (the map equals the unfaulted frame's).
RGB_FAULTS = {
    "wrong_shape": "reject", "chw": "reject", "float32": "reject", "four_channels": "reject",
    "gray": "reject", "empty": "reject", "none": "reject", "list": "reject", "int64": "reject",
    "constant": {"rgb_constant"}, "zero": {"rgb_constant"},
    "non_contiguous": "clean", "read_only": "clean", "fortran": "clean",
    "masked_pixels": "reject", "all_masked": "reject", "memoryview": "reject",
    "masked_none": "clean", "subclass": "clean",
}
DEPTH_FAULTS = {
    "missing": {"depth_absent"}, "wrong_shape": "reject", "transposed": "reject", "int32": "reject",
    "bool": "reject", "object": "reject", "empty": "reject", "rank3": "reject", "list": "reject",
    "nan_pixels": {"depth_frame_nonfinite_pixels"}, "inf_pixels": {"depth_frame_nonfinite_pixels"},
    "all_nan": {"depth_frame_nonfinite_pixels"}, "negative_pixels": {"depth_frame_implausible_pixels"},
    "absurd_pixels": {"depth_frame_implausible_pixels"}, "constant": {"depth_frame_constant"},
    "zero": {"depth_frame_constant"},
    "non_contiguous": "clean", "read_only": "clean", "float32": "clean", "big_endian": "clean",
    "masked_pixels": {"depth_frame_nonfinite_pixels"}, "all_masked": {"depth_frame_nonfinite_pixels"},
    "millimetres": {"depth_likely_millimetres"}, "memoryview": "reject",
    "masked_none": "clean", "matrix": "clean", "big_endian_uint16": "clean", "uint16": "clean",
}
THERMAL_FAULTS = {
    "missing": {"thermal_absent"}, "wrong_shape": "reject", "other_grid": "reject", "uint16": "reject",
    "int8": "reject", "empty": "reject", "rank3": "reject", "complex": "reject",
    "nan_pixels": {"thermal_frame_nonfinite_pixels"}, "inf_pixels": {"thermal_frame_nonfinite_pixels"},
    "all_nan": {"thermal_frame_nonfinite_pixels"}, "absurd_hot": {"thermal_frame_implausible_pixels"},
    "below_absolute_zero": {"thermal_frame_implausible_pixels"}, "constant": {"thermal_frame_constant"},
    "zero": {"thermal_frame_constant"},
    "non_contiguous": "clean", "read_only": "clean", "float16_exact": "clean", "float32": "clean",
    "masked_pixels": {"thermal_frame_nonfinite_pixels"}, "all_masked": {"thermal_frame_nonfinite_pixels"},
    "kelvin": {"thermal_likely_kelvin"}, "memoryview": "reject", "list": "reject",
    "masked_none": "clean", "matrix": "clean", "big_endian": "clean",
}


@dataclass
class Case:
    frames: dict
    reject: bool = False
    clean: bool = True
    flags: set = field(default_factory=set)
    counts: dict = field(default_factory=dict)  # flag -> exact pixel count


def _pixels(rng, shape, fraction):
    n = max(1, int(fraction * shape[0] * shape[1]))
    flat = rng.choice(shape[0] * shape[1], size=n, replace=False)
    return np.unravel_index(flat, shape)


def _layout(name, frame):
    if name == "non_contiguous":
        big = np.zeros((frame.shape[0], frame.shape[1] * 2, *frame.shape[2:]), frame.dtype)
        big[:, ::2] = frame
        return big[:, ::2]
    if name == "read_only":
        out = frame.copy()
        out.flags.writeable = False
        return out
    if name == "fortran":
        return np.asfortranarray(frame)
    if name == "masked_none":
        return np.ma.masked_array(frame, mask=np.zeros(frame.shape, bool))
    if name == "matrix":
        return np.matrix(frame)
    if name == "subclass":
        return frame.view(Tagged)
    return None


class Tagged(np.ndarray):
    """An ndarray subclass whose arithmetic raises: a stage that gets one was not handed a plain array."""

    def __array_ufunc__(self, *args, **kwargs):
        raise RuntimeError("Tagged arrays do no arithmetic")


def plain_copy(name, frame, base):
    """The values of a clean frame as a plain, native, contiguous array of the base frame's
    dtype (uint16 depth stays uint16: its values are raw units)."""
    if frame is None:
        return None
    x = np.asarray(np.ma.getdata(frame)).view(np.ndarray)
    if name == "depth" and x.dtype.kind == "u":
        return np.ascontiguousarray(x.astype(np.uint16))
    return np.ascontiguousarray(x).astype(base.dtype)


def corrupt(name, frame, fault, rng, fraction, sizes):
    """``frame`` with ``fault`` applied, and the exact pixel count it damages (or None)."""
    h, w = frame.shape[:2]
    if fault is None:
        return frame, None
    moved = _layout(fault, frame)
    if moved is not None:
        return moved, None
    f = frame.astype(np.float64) if name != "rgb" else frame
    simple = {
        "missing": None, "none": None,
        "wrong_shape": frame[: h - 1],
        "chw": np.ascontiguousarray(np.moveaxis(frame, -1, 0)) if frame.ndim == 3 else None,
        "transposed": frame.T,
        "float32": frame.astype(np.float32),
        "four_channels": np.zeros((h, w, 4), np.uint8),
        "gray": frame[..., 0] if frame.ndim == 3 else None,
        "empty": np.zeros((0,) * frame.ndim, frame.dtype),
        "list": frame.tolist(),
        "int64": frame.astype(np.int64),
        "int32": frame.astype(np.int32),
        "int8": frame.astype(np.int8),
        "uint16": (np.round(frame * 1000).astype(np.uint16) if name == "depth" else frame.astype(np.uint16)),
        "bool": frame > 0,
        "object": frame.astype(object),
        "complex": frame.astype(np.complex64),
        "rank3": frame[..., None],
        "other_grid": np.zeros(sizes["other_grid"], np.float32),
        "big_endian": frame.astype(">f8"),
        "float16_exact": np.round(frame).astype(np.float16),  # integer Celsius: exact in float16
        "zero": np.zeros_like(frame),
        "constant": np.full_like(frame, 7 if name == "rgb" else 1.5),
    }
    if fault in simple:
        return simple[fault], None
    made = {
        "big_endian_uint16": lambda: np.round(f * 1000).astype(">u2"),  # millimetres, z16's own unit
        "memoryview": lambda: memoryview(np.ascontiguousarray(frame)),
        "millimetres": lambda: f * 1000.0,
        "kelvin": lambda: f + 273.15,
    }
    if fault in made:
        return made[fault](), None
    out = f.copy()
    if fault == "all_nan":
        out[:] = np.nan
        return out, out.size
    if fault == "all_masked":
        return np.ma.masked_all(frame.shape, frame.dtype), None if name == "rgb" else out.size
    where = _pixels(rng, (h, w), fraction)
    if fault == "masked_pixels":
        mask = np.zeros(frame.shape, bool)
        mask[where] = True
        data = frame.copy()
        if name != "rgb":
            data[where] = rng.choice([-1e6, 1e6, 0.0])  # what a driver leaves under its mask: ignored
        return np.ma.masked_array(data, mask=mask), len(where[0])
    value = {"nan_pixels": np.nan, "inf_pixels": rng.choice([np.inf, -np.inf]), "negative_pixels": -2.5,
             "absurd_pixels": 1e30, "absurd_hot": 1e6, "below_absolute_zero": -300.0}[fault]
    out[where] = value
    return out, len(where[0])


#: Faults that set the chosen pixels to one finite value: at a fraction of 1 the frame is constant.
ONE_VALUE_FAULTS = ("negative_pixels", "absurd_pixels", "absurd_hot", "below_absolute_zero")


def build_case(base, faults, invalid, seed, fraction, sizes) -> Case:
    rng = np.random.default_rng(seed)
    case = Case(frames={})
    for name, fault, table in (("rgb", faults[0], RGB_FAULTS), ("depth", faults[1], DEPTH_FAULTS),
                               ("thermal", faults[2], THERMAL_FAULTS)):
        frame, count = corrupt(name, base[name], fault, rng, fraction, sizes)
        case.frames[name] = frame
        if fault is None:
            continue
        if name in invalid and frame is not None:
            case.flags.add(f"{name}_invalid")  # dropped before it is looked at
            case.clean = False
            continue
        outcome = table[fault]
        if fault in ONE_VALUE_FAULTS and count == np.asarray(frame).shape[0] * np.asarray(frame).shape[1]:
            # every pixel set to the one finite value: a constant frame, and one fault, one flag
            outcome, count = {f"{name}_frame_constant"}, None
        if outcome == "reject":
            case.reject = True
        elif outcome != "clean":
            case.clean = False
            case.flags |= outcome
            if count is not None:
                (key,) = outcome
                case.counts[key] = count
    for name in invalid:
        if faults[("rgb", "depth", "thermal").index(name)] is None:
            case.flags.add(f"{name}_invalid")
            case.clean = False
    return case


fault_choice = lambda table: st.one_of(st.none(), st.sampled_from(sorted(table)))  # noqa: E731


@pytest.fixture(scope="module")
def seg(small_onnx) -> Segmenter:
    return Segmenter(small_onnx, device="cpu", calibration=SMALL_CALIBRATION,
                     stream=False)  # unrelated frames, one scene again and again: not a stuck camera


@pytest.fixture(scope="module")
def bases():
    """Raw frames of three scenes, and the same registered and cropped to the model grid."""
    reg = Registrar(SMALL_CALIBRATION)
    raw, registered = [], []
    for seed in range(3):
        s = synthetic_scene(SMALL_CALIBRATION, seed=seed)
        raw.append({"rgb": s.rgb, "depth": s.depth.astype(np.float64), "thermal": s.thermal.astype(np.float64)})
        d = s.depth.astype(np.float64)
        registered.append({"rgb": np.ascontiguousarray(reg.crop(s.rgb)), "depth": np.ascontiguousarray(reg.crop(d)),
                           "thermal": reg.register(s.thermal.astype(np.float64), d)})
    return raw, registered


@pytest.fixture(scope="module")
def tally():
    counts = Counter()
    yield counts
    log_event("fuzz", **counts)


def check_result(seg, result, case):
    assert result.labels.shape == seg.size and result.labels.dtype == np.uint8
    assert result.confidence.shape == seg.size and result.confidence.dtype == np.float32
    assert np.all(np.isfinite(result.confidence)) and np.all((result.confidence > 0) & (result.confidence <= 1))
    assert int(result.labels.max()) < seg.info.n_classes
    assert np.all(np.isfinite(result.cost_map()))
    missing = case.flags - set(result.flags)
    assert not missing, f"degraded input not flagged: {missing} (flags {result.flags})"
    for key, n in case.counts.items():
        assert result.flags[key] == n, (key, result.flags[key], n)
    for m in ("depth", "thermal"):
        if f"{m}_absent" in result.flags or f"{m}_constant" in result.flags:
            assert m not in result.modalities
    if case.clean:
        assert result.flags == {}, result.flags


def run_case(seg, bases, tally, entry, scene, faults, invalid, seed, fraction):
    raw, registered = bases
    base = (raw if entry == "raw" else registered)[scene]
    # A thermal frame of the other entry point's size: raw thermal on the depth grid, or
    # registered thermal on the raw thermal grid.
    sizes = {"other_grid": (raw if entry == "registered" else registered)[scene]["thermal"].shape}
    case = build_case(base, faults, invalid, seed, fraction, sizes)
    call = seg.segment if entry == "raw" else seg.segment_registered
    tally["frames"] += 1
    tally["bad"] += any(f is not None for f in faults) or bool(invalid)
    try:
        result = call(case.frames["rgb"], case.frames["depth"], case.frames["thermal"], invalid=invalid)
    except InputError as exc:
        assert case.reject, f"rejected a frame that should give a map: {exc}"
        assert "\n" not in str(exc)
        tally["rejected"] += 1
    else:
        assert not case.reject, f"accepted a bad frame: faults {faults}"
        check_result(seg, result, case)
        tally["flagged" if result.flags else "clean"] += 1
        if case.clean:
            # The same values in a plain layout and the base frame's dtype.
            same = {k: plain_copy(k, case.frames[k], base[k]) for k in base}
            plain = call(same["rgb"], same["depth"], same["thermal"])
            assert np.array_equal(result.labels, plain.labels)
            assert np.array_equal(result.confidence, plain.confidence)


@pytest.fixture(scope="module")
def reference(seg, bases):
    raw = bases[0][0]
    return seg.segment(raw["rgb"], raw["depth"], raw["thermal"])


def still_good(seg, bases, reference):
    raw = bases[0][0]
    r = seg.segment(raw["rgb"], raw["depth"], raw["thermal"])
    assert r.flags == {} and np.array_equal(r.labels, reference.labels)
    assert np.array_equal(r.confidence, reference.confidence)


frame_args = dict(
    scene=st.integers(0, 2),
    faults=st.tuples(fault_choice(RGB_FAULTS), fault_choice(DEPTH_FAULTS), fault_choice(THERMAL_FAULTS)),
    invalid=st.sets(st.sampled_from(["depth", "thermal"]), max_size=2),
    seed=st.integers(0, 2**32 - 1),
    fraction=st.sampled_from([0.0, 0.001, 0.05, 0.5, 1.0]),
)


@given(**frame_args)
def test_fuzz_raw_frames(seg, bases, tally, reference, scene, faults, invalid, seed, fraction):
    run_case(seg, bases, tally, "raw", scene, faults, invalid, seed, fraction)
    still_good(seg, bases, reference)


@given(**frame_args)
def test_fuzz_registered_frames(seg, bases, tally, reference, scene, faults, invalid, seed, fraction):
    run_case(seg, bases, tally, "registered", scene, faults, invalid, seed, fraction)
    still_good(seg, bases, reference)


@given(
    kind=st.sampled_from(["nan", "inf", "shape", "dtype", "modalities_nan", "modalities_rgb_off",
                          "modalities_shape", "modalities_text", "none", "ok",
                          "huge", "negative", "above_one", "masked", "modalities_huge", "modalities_above_one",
                          "modalities_negative", "big_endian", "masked_none", "subclass", "modalities_half"]),
    seed=st.integers(0, 2**32 - 1),
)
def test_fuzz_tensor_input(seg, bases, tally, reference, kind, seed):
    rng = np.random.default_rng(seed)
    image = rng.random((1, 5, *SMALL_SIZE), dtype=np.float32)
    modalities = None
    if kind == "nan":
        image.reshape(-1)[rng.integers(image.size)] = np.nan
    elif kind == "inf":
        image.reshape(-1)[rng.integers(image.size)] = np.inf
    elif kind == "shape":
        image = image[:, :4]
    elif kind == "dtype":
        image = image.astype(np.float64)
    elif kind == "none":
        image = None
    elif kind == "modalities_nan":
        modalities = np.array([1, np.nan, 1], np.float32)
    elif kind == "modalities_rgb_off":
        modalities = np.array([0, 1, 1], np.float32)
    elif kind == "modalities_shape":
        modalities = np.ones(4, np.float32)
    elif kind == "modalities_text":
        modalities = "all of them"
    elif kind in ("huge", "negative", "above_one"):
        value = {"huge": 3e38, "negative": -rng.uniform(1e-6, 1e6), "above_one": 1 + rng.uniform(1e-6, 1e6)}[kind]
        image.reshape(-1)[rng.integers(image.size, size=rng.integers(1, 100))] = value
    elif kind == "masked":
        image = np.ma.masked_array(image, mask=rng.random(image.shape) < 0.01)
    elif kind in ("modalities_huge", "modalities_above_one", "modalities_negative"):
        modalities = np.ones(3, np.float32)
        modalities[rng.integers(3)] = {"modalities_huge": 3e38, "modalities_above_one": 1.5,
                                       "modalities_negative": -0.5}[kind]
    layout = {"big_endian": lambda x: x.astype(">f4"), "masked_none": np.ma.masked_array,
              "subclass": lambda x: x.view(Tagged)}.get(kind)
    ok = kind in ("ok", "modalities_half") or layout is not None
    if kind == "modalities_half":
        modalities = np.array([1, 0.5, 0.5], np.float32)
    tally["frames"] += 1
    tally["bad"] += not ok
    if ok:
        r = seg.segment_tensor(layout(image) if layout else image, modalities)
        assert np.all(np.isfinite(r.confidence)) and r.labels.shape == seg.size
        assert r.usable and r.flags == {}
        if layout is not None:
            plain = seg.segment_tensor(image)
            assert np.array_equal(r.labels, plain.labels) and np.array_equal(r.confidence, plain.confidence)
        tally["clean"] += 1
    else:
        with pytest.raises(InputError):
            seg.segment_tensor(image, modalities)
        tally["rejected"] += 1
    still_good(seg, bases, reference)


def test_every_fault_kind_is_reachable():
    """The strategies above draw from these tables; a fault added to a table is fuzzed."""
    for table in (RGB_FAULTS, DEPTH_FAULTS, THERMAL_FAULTS):
        for outcome in table.values():
            assert outcome in ("reject", "clean") or (isinstance(outcome, set) and outcome)
