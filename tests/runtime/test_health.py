"""Sensor health over a stream (omniunet_edge.health), through a real Segmenter on the small
export: a stuck camera, a depth stream gone to zeros and a thermal drift are flagged on the
frame the rule says and not before; a still or a varying stream of the runtime's own
synthetic scenes raises nothing; a new stream, or stream=False, forgets the frames."""

from __future__ import annotations

import numpy as np
import pytest

from omniunet_edge import health
from omniunet_edge.errors import InputError
from omniunet_edge.ros.messages import diagnostic
from omniunet_edge.sample import synthetic_scene
from omniunet_edge.segmenter import Segmenter

from ..conftest import SMALL_CALIBRATION

#: Frames of a rover standing still: one scene, the sensor noise drawn anew each frame.
STILL = [synthetic_scene(SMALL_CALIBRATION, seed=k) for k in range(14)]
#: A rover on the move: a different scene each frame.
MOVING = [synthetic_scene(SMALL_CALIBRATION, seed=k, vary=True) for k in range(14)]
STREAM_FLAGS = ("rgb_stuck", "depth_stuck", "thermal_stuck", "depth_lost", "thermal_drift")


@pytest.fixture()
def seg(small_onnx) -> Segmenter:
    return Segmenter(small_onnx, device="cpu", calibration=SMALL_CALIBRATION)


def run(seg, frames) -> list[dict[str, int]]:
    """The flags of each frame of ``frames`` (rgb, depth, thermal), in order."""
    return [dict(seg.segment(*f).flags) for f in frames]


def still(n: int, **fixed):
    """``n`` still frames (rgb, depth, thermal), with the sensors in ``fixed`` replaced."""
    return [tuple(fixed.get(m, getattr(s, m)) for m in ("rgb", "depth", "thermal")) for s in STILL[:n]]


def first_flagged(flags: list[dict[str, int]], name: str) -> int | None:
    """1-based index of the first frame that carries ``name``."""
    return next((k + 1 for k, f in enumerate(flags) if name in f), None)


@pytest.mark.parametrize("sensor", ["thermal", "rgb", "depth"])
def test_a_stuck_camera_is_flagged_on_its_fifth_identical_frame(seg, sensor):
    """One sensor repeats its first frame while the others go on: frames 1-4 carry nothing,
    frame 5 (the 4th repeat) is ``{sensor}_stuck`` = 5, and the count goes on with the
    repeats; the other sensors are never flagged."""
    flags = run(seg, still(12, **{sensor: getattr(STILL[0], sensor)}))
    assert flags[:4] == [{}] * 4
    assert flags[4:] == [{f"{sensor}_stuck": k} for k in range(5, 13)]
    assert first_flagged(flags, f"{sensor}_stuck") == health.STUCK_REPEATS + 1 == 5 <= health.WINDOW
    # The camera comes back: the next frame is not stuck, and the count starts again.
    assert seg.segment(STILL[12].rgb, STILL[12].depth, STILL[12].thermal).flags == {}


def test_a_near_exact_repeat_is_a_repeat_and_noise_is_not(seg):
    """A stuck thermal frame with a few pixels that flicker (under 1 % of them) is stuck; one
    whose every pixel moves by the Optris' 0.01 K quantum, a still camera's noise, is not."""
    base = STILL[0].thermal
    flicker = []
    for k in range(6):
        t = base.copy()
        t.flat[k * 7:k * 7 + 3] += 0.5  # three hot pixels of 4800
        flicker.append(t)
    flags = run(seg, [(s.rgb, s.depth, t) for s, t in zip(STILL, flicker)])
    assert first_flagged(flags, "thermal_stuck") == 5
    seg.reset_stream()
    rng = np.random.default_rng(3)
    noisy = [(s.rgb, s.depth, (base + 0.01 * rng.choice([-1, 1], base.shape)).astype(np.float32)) for s in STILL[:8]]
    assert run(seg, noisy) == [{}] * 8


def test_a_caller_that_refills_one_buffer_is_not_stuck(seg):
    """The stream keeps copies: a driver that writes each new frame into the same array is a
    healthy stream, not a repeat of itself."""
    rgb, depth, thermal = (np.empty_like(getattr(STILL[0], m)) for m in ("rgb", "depth", "thermal"))
    flags = []
    for s in STILL[:8]:
        rgb[...], depth[...], thermal[...] = s.rgb, s.depth, s.thermal
        flags.append(seg.segment(rgb, depth, thermal).flags)
    assert flags == [{}] * 8


def test_a_depth_stream_gone_to_zeros_is_flagged_on_its_third_empty_frame(seg):
    """Depth all zeros from frame 3 on: each empty frame has its own flags (depth constant,
    thermal with nowhere to go); ``depth_lost`` comes on the 3rd empty frame, counting them."""
    zeros = np.zeros_like(STILL[0].depth)
    frames = still(2) + still(8, depth=zeros)[2:]
    flags = run(seg, frames)
    assert flags[:2] == [{}, {}]
    per_frame = {"depth_frame_constant": 1, "thermal_unregistrable_without_depth": 1}
    assert flags[2:4] == [per_frame] * 2
    assert flags[4:] == [{**per_frame, "depth_lost": k} for k in range(3, 7)]
    assert first_flagged(flags, "depth_lost") - 2 == health.DEPTH_LOST_FRAMES == 3


def test_nearly_all_zero_depth_is_lost_though_no_single_frame_says_so(seg):
    """Depth with 5 % of its pixels left (the rest 0, as the RealSense marks no depth): no
    per-frame flag, but the stream is lost on the 3rd such frame."""
    rng = np.random.default_rng(0)
    frames = []
    for s in STILL[:6]:
        d = s.depth.copy()
        d[rng.random(d.shape) > 0.05] = 0.0
        frames.append((s.rgb, d, s.thermal))
    flags = run(seg, frames)
    assert [f.get("depth_lost") for f in flags] == [None, None, 3, 4, 5, 6]
    assert flags[0] == {} and all(set(f) <= {"depth_lost"} for f in flags)


def test_a_thermal_offset_drifting_while_the_scene_holds_still_is_flagged(seg):
    """Thermal + 0.6 K a frame, RGB and depth still: the median has moved 2.4 K >= DRIFT_C
    from frame 1 on frame 5 (1.8 K on frame 4), so ``thermal_drift`` = 5 frames spanned from
    frame 5, and it never spans more than the window."""
    frames = [(s.rgb, s.depth, s.thermal + np.float32(0.6 * k)) for k, s in enumerate(STILL[:13])]
    flags = run(seg, frames)
    assert flags[:4] == [{}] * 4
    assert [f["thermal_drift"] for f in flags[4:]] == [5, 6, 7, 8, 9, 10, 10, 10, 10]
    assert all(set(f) == {"thermal_drift"} for f in flags[4:])
    assert first_flagged(flags, "thermal_drift") == 5 <= health.WINDOW


@pytest.mark.parametrize(("rate", "frame"), [(0.23, 10), (0.2, None)])
def test_the_slowest_drift_flagged_is_2_k_over_the_window(seg, rate, frame):
    """0.23 K a frame reaches DRIFT_C over 9 frames: flagged on the 10th, the last the window
    allows; 0.2 K a frame (1.8 K over the window) is never flagged."""
    frames = [(s.rgb, s.depth, s.thermal + np.float32(rate * k)) for k, s in enumerate(STILL)]
    assert first_flagged(run(seg, frames), "thermal_drift") == frame


def test_a_sudden_thermal_offset_in_a_still_scene_is_flagged_at_once(seg):
    """+5 K from frame 4 on while nothing else changes: flagged on frame 4 against frames
    1-3 (4 frames spanned), and the flag clears once the window holds only the new offset."""
    frames = [(s.rgb, s.depth, s.thermal + np.float32(5.0 if k >= 3 else 0.0)) for k, s in enumerate(STILL[:14])]
    flags = run(seg, frames)
    assert flags[:3] == [{}] * 3
    # Frame 12 still sees frame 3 (10 frames spanned); frame 13 sees frames 4-12 only.
    assert [f.get("thermal_drift") for f in flags[3:]] == [4, 5, 6, 7, 8, 9, 10, 10, 10, None, None]


def test_the_drift_rule_needs_a_still_scene(seg):
    """The same thermal ramp on a moving rover (a new scene each frame) is not a drift: the
    scene's own temperatures change with it (the limit of the rule)."""
    frames = [(s.rgb, s.depth, s.thermal + np.float32(0.6 * k)) for k, s in enumerate(MOVING)]
    assert run(seg, frames) == [{}] * len(MOVING)


@pytest.mark.parametrize("frames", [STILL, MOVING], ids=["still", "moving"])
def test_no_false_flag_on_a_normal_stream(seg, frames):
    """Fourteen frames of the runtime's synthetic scene, standing still (only the noise
    changes) or moving (a new layout and pitch each frame): not one flag."""
    assert run(seg, [(s.rgb, s.depth, s.thermal) for s in frames]) == [{}] * len(frames)


def test_reset_stream_and_stream_off(seg, small_onnx):
    """reset_stream() forgets the repeats seen; a Segmenter built with stream=False never
    flags a stream fault; stream must be a bool."""
    frames = still(8, thermal=STILL[0].thermal)
    assert first_flagged(run(seg, frames[:4]), "thermal_stuck") is None
    seg.reset_stream()
    assert first_flagged(run(seg, frames[4:]), "thermal_stuck") is None  # 4 frames of a new stream
    assert "thermal_stuck" in seg.segment(*frames[0]).flags  # the new stream's 5th
    off = Segmenter(small_onnx, device="cpu", calibration=SMALL_CALIBRATION, stream=False)
    assert run(off, still(8, thermal=STILL[0].thermal)) == [{}] * 8
    off.reset_stream()  # nothing to forget: no error
    with pytest.raises(InputError, match="^stream must be True or False, got 'yes'"):
        Segmenter(small_onnx, device="cpu", calibration=SMALL_CALIBRATION, stream="yes")


def test_prepare_and_warmup_are_not_frames_of_the_stream(seg):
    """warmup() and prepare() run the built-in sample or a caller's frame without segmenting
    it: they never count as the stream's frames."""
    seg.warmup(runs=3)
    for _ in range(6):
        seg.prepare(*still(1)[0])
    assert run(seg, still(4, thermal=STILL[0].thermal)) == [{}] * 4


def test_segment_registered_streams_too(seg):
    """Registered frames (the BASEPROD layout) go through the same rules."""
    from omniunet_edge.registration import Registrar

    reg = Registrar(SMALL_CALIBRATION)
    thermal = reg.register(STILL[0].thermal, STILL[0].depth.astype(np.float64))
    flags = [seg.segment_registered(np.ascontiguousarray(reg.crop(s.rgb)), reg.crop(s.depth), thermal).flags
             for s in STILL[:6]]
    assert first_flagged(flags, "thermal_stuck") == 5


def test_the_diagnostic_warns_with_the_stream_flag(seg):
    """/diagnostics of a stuck thermal camera's 5th frame: WARN, the flag named in the message
    and its count among the values."""
    for f in still(4, thermal=STILL[0].thermal):
        seg.segment(*f)
    r = seg.segment(*still(5, thermal=STILL[0].thermal)[4])
    d = diagnostic(r, seg.stats())
    assert d.level == 1 and d.message == "degraded input: thermal_stuck"
    assert ("flag_thermal_stuck", "5") in d.values


def test_every_stream_flag_is_named_by_flags():
    """The names the rules give are flags' (the one owner)."""
    from omniunet_edge import flags

    assert {flags.flag(flags.STUCK, m) for m in ("rgb", "depth", "thermal")} | {flags.DEPTH_LOST, flags.THERMAL_DRIFT} \
        == set(STREAM_FLAGS)
