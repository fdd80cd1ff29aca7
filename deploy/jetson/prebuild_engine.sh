#!/usr/bin/env bash
# Build the TensorRT engine of a model into the persistent cache, so the rover's first
# frame does not wait minutes for it, then check that the model is fit to fly on this
# device (omniunet-check on TensorRT against the CPU). Run it as the service user after
# every model change or JetPack upgrade: the cache key holds the model's sha256 and the
# TensorRT version, so a stale engine is never reused.
# NOT RUN ON A JETSON by the project (tests/check/test_deploy_check.py runs it with stubs).
#
#   sudo -u omniunet deploy/jetson/prebuild_engine.sh /var/lib/omniunet/models/omniunet_720x900.onnx [calibration.json]
#
# Exit 0 only when omniunet-check says "fit to fly"; exit 1 when the build fails or the
# model is "not fit": then do not enable omniunet.service (install.sh --model does not).
# Reports go to $OMNIUNET_REPORTS (default $OMNIUNET_CACHE/reports): <model>.check.json, and
# where polygraphy is installed (on PATH or in the venv) <model>.capability.txt (polygraphy inspect capability) with
# its dumps in <model>.capability/. More omniunet-check arguments (a latency budget, your
# frames): OMNIUNET_CHECK_ARGS="--budget-ms 700 --frames /var/lib/omniunet/frames".
set -euo pipefail

MODEL=${1:?usage: prebuild_engine.sh MODEL.onnx [calibration.json]}
CAL=${2:-}
PREFIX=${OMNIUNET_PREFIX:-/opt/omniunet}
export OMNIUNET_CACHE=${OMNIUNET_CACHE:-/var/cache/omniunet}
REPORTS=${OMNIUNET_REPORTS:-$OMNIUNET_CACHE/reports}
read -r -a extra <<< "${OMNIUNET_CHECK_ARGS:-}"

args=(--model "$MODEL" --device tensorrt --prebuild)
check=(--device tensorrt)
if [[ -n $CAL ]]; then
    args+=(--calibration "$CAL")
    check+=(--calibration "$CAL")
fi
echo "building the TensorRT engine of $MODEL into $OMNIUNET_CACHE/tensorrt (minutes on an Orin Nano)"
if ! "$PREFIX/venv/bin/omniunet-serve" "${args[@]}"; then
    echo "prebuild_engine.sh: the engine build or warm-up of $MODEL failed: not fit, do not enable omniunet.service" >&2
    exit 1
fi
ls -l "$OMNIUNET_CACHE/tensorrt"

name=$(basename "$MODEL" .onnx)
mkdir -p "$REPORTS"
report="$REPORTS/$name.check.json"
echo "checking $MODEL on TensorRT against the CPU (omniunet-check; report $report)"
status=0
"$PREFIX/venv/bin/omniunet-check" "$MODEL" "${check[@]}" "${extra[@]}" --json "$report" || status=$?

# TensorRT's own view of the graph, for the bug report; the verdict stays omniunet-check's.
polygraphy=$(command -v polygraphy || true)
if [[ -z $polygraphy && -x $PREFIX/venv/bin/polygraphy ]]; then
    polygraphy=$PREFIX/venv/bin/polygraphy
fi
if [[ -n $polygraphy ]]; then
    capability="$REPORTS/$name.capability.txt"
    echo "polygraphy inspect capability $MODEL (report $capability)"
    if ! "$polygraphy" inspect capability "$MODEL" -o "$REPORTS/$name.capability" >"$capability" 2>&1; then
        echo "prebuild_engine.sh: polygraphy inspect capability failed; see $capability" >&2
    fi
fi

if [[ $status -ne 0 ]]; then
    echo "prebuild_engine.sh: $MODEL is NOT FIT to fly on this device (omniunet-check exit $status):" \
        "do not enable omniunet.service; report $report" >&2
    exit 1
fi
echo "fit to fly: $MODEL (report $report)"
