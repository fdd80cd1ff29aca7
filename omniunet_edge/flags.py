"""Names of the flags a :class:`~omniunet_edge.result.Segmentation` can carry.

The one owner of every flag name. A flag is ``name -> count``: a pixel count for a
per-pixel fault, 1 for a whole-frame condition, the frames it has held for a stream
condition (:mod:`health`). Templates take the sensor name ``m`` ("depth" or "thermal";
"rgb" where stated) through :func:`flag`.
"""

from __future__ import annotations

# -- the frames the network saw (normalise) -------------------------------------------------
#: NaN/inf pixels in the registered, cropped channel; they are left out of min-max and set to 0.
NONFINITE = "{m}_nonfinite_pixels"
#: A constant registered channel: it carries no information, so the modality is switched off.
CONSTANT = "{m}_constant"
#: The sensor's frame did not arrive (None).
ABSENT = "{m}_absent"
#: The frame arrived but the model has no tokenizer for this sensor.
UNUSED_BY_MODEL = "{m}_not_in_model"
#: A constant RGB frame (lens cap, dead camera): the network still runs on it.
RGB_CONSTANT = "rgb_constant"

# -- whole sensor frames, before registration and crop (checks.sensor_faults) --------------
#: One flag per fault (checks: "One fault, one flag"). A frame with every pixel missing, a
#: constant frame and a unit fault switch the sensor off before registration, with that
#: flag alone (no ``{m}_absent``, ``{m}_constant`` or ``{m}_nonfinite_pixels`` beside it).
FRAME_NONFINITE = "{m}_frame_nonfinite_pixels"
FRAME_IMPLAUSIBLE = "{m}_frame_implausible_pixels"
FRAME_CONSTANT = "{m}_frame_constant"
#: The frame's statistics say it is in another unit than the API's (value 1; the thresholds
#: are :mod:`checks`' ``KELVIN_*`` and ``MILLIMETRE_MEDIAN``): thermal in Kelvin instead of
#: Celsius, float depth in millimetres instead of metres. The sensor is switched off (never
#: rescaled), the same way for both.
THERMAL_LIKELY_KELVIN = "thermal_likely_kelvin"
DEPTH_LIKELY_MILLIMETRES = "depth_likely_millimetres"

# -- what the caller or the rig said ------------------------------------------------------
#: The driver flagged the frame invalid (``invalid=`` of the segment calls); it was dropped.
INVALID = "{m}_invalid"
#: Thermal arrived without usable depth (none, invalid, or switched off by a whole-frame
#: fault): there is nowhere to project it onto, so it is switched off (no ``thermal_absent``).
THERMAL_UNREGISTRABLE = "thermal_unregistrable_without_depth"

# -- the sensors over a stream (health.StreamHealth; rules and thresholds there) ------------
#: A stream condition's value is the number of frames it has held, this frame included.
#: The sensor's frames repeat (identical, or all but a few pixels): the camera is stuck ("rgb",
#: "depth" or "thermal"); the value is the identical frames in a row.
STUCK = "{m}_stuck"
#: Depth arrived with (nearly) no valid pixel (zeros, NaN) in several frames in a row.
DEPTH_LOST = "depth_lost"
#: The thermal frame's median moved while RGB and depth show the same scene: its offset is
#: drifting away from the scene; the value is the frames between the two compared, both included.
THERMAL_DRIFT = "thermal_drift"

# -- the model's own output (checks.output_fault) ------------------------------------------
#: The network's output broke the contract (a label >= the class count, a confidence that is
#: NaN/inf or outside [0, 1], or outputs of the wrong shape or dtype); the value is the number
#: of bad pixels. The map is unusable: every pixel is label 0 (void/unknown) with confidence
#: 0, ``Segmentation.usable`` is False and ``cost_map()`` is ``result.UNKNOWN_COST`` everywhere.
MODEL_OUTPUT_INVALID = "model_output_invalid"
#: The frame is unlike the set the model's confidence was fitted on: its ``ood_score`` is above
#: the fit's threshold (:mod:`confidence`; value 1). The map is still returned.
OUT_OF_DISTRIBUTION = "out_of_distribution"

# -- timing -------------------------------------------------------------------------------
#: The result took longer than its deadline (it is still returned).
LATE = "late"


def flag(template: str, modality: str) -> str:
    """The flag name of ``template`` for one sensor: ``flag(CONSTANT, "depth")`` is
    ``"depth_constant"``."""
    return template.format(m=modality)
