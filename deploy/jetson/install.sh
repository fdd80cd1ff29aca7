#!/usr/bin/env bash
# Install omniunet-edge (runtime only, no torch) on a Jetson Orin Nano with JetPack 6.x.
# NOT RUN ON A JETSON by the project: written against NVIDIA's documentation; see README.md.
#
#   sudo deploy/jetson/install.sh [--prefix /opt/omniunet] [--index URL] [--model MODEL.onnx]
#
# With --model: installs MODEL.onnx as the service's model, builds its TensorRT engine and
# runs omniunet-check (prebuild_engine.sh), and enables omniunet.service only when the check
# says "fit to fly"; on "not fit" the unit is left (or made) disabled and this exits 1.
# Without: copy an exported model to /var/lib/omniunet/models/, run prebuild_engine.sh once,
# and enable the service (omniunet.service) only if it says "fit to fly".
set -euo pipefail

PREFIX=/opt/omniunet
INDEX=${OMNIUNET_ORT_INDEX:-https://pypi.jetson-ai-lab.io/jp6/cu126}
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
REPO=$(cd "$HERE/../.." && pwd)
MODEL=
# The model path omniunet.service's ExecStart names.
SERVICE_MODEL=/var/lib/omniunet/models/omniunet_720x900.onnx

while [[ $# -gt 0 ]]; do
    case $1 in
        --prefix) PREFIX=$2; shift 2 ;;
        --index) INDEX=$2; shift 2 ;;
        --model) MODEL=$2; shift 2 ;;
        -h|--help) sed -n '2,11p' "$0"; exit 0 ;;
        *) echo "install.sh: unknown argument $1" >&2; exit 2 ;;
    esac
done

if [[ -n $MODEL && ! -f $MODEL ]]; then
    echo "install.sh: --model $MODEL is not a file" >&2
    exit 2
fi

if [[ $(id -u) -ne 0 ]]; then
    echo "install.sh: run as root (sudo): it installs system packages and a service user" >&2
    exit 1
fi

# JetPack 6 is L4T R36; the wheels pinned here are built for it.
if [[ -r /etc/nv_tegra_release ]]; then
    release=$(head -n 1 /etc/nv_tegra_release)
    if [[ $release != *"R36"* ]]; then
        echo "install.sh: this is not JetPack 6 (L4T R36): $release" >&2
        echo "  pick the onnxruntime-gpu wheel for your JetPack in requirements-jetson.txt" >&2
        exit 1
    fi
else
    echo "install.sh: /etc/nv_tegra_release not found: not a Jetson? continuing for a dry run" >&2
fi

apt-get update
apt-get install -y --no-install-recommends python3-venv python3-pip
# CUDA, cuDNN and TensorRT come with JetPack (the nvidia-jetpack packages, preinstalled on
# the SD-card image); onnxruntime-gpu loads them from the system.
if ! ldconfig -p | grep -q 'libnvinfer\.so\.10'; then
    echo "install.sh: TensorRT 10 (libnvinfer.so.10) not found: apt-get install nvidia-jetpack first" >&2
    exit 1
fi

# The GPU device nodes on a Jetson belong to the video group.
id omniunet >/dev/null 2>&1 || useradd --system --home-dir /var/lib/omniunet --shell /usr/sbin/nologin \
    --groups video omniunet
install -d -o omniunet -g omniunet /var/lib/omniunet /var/lib/omniunet/models /var/cache/omniunet

python3 -m venv "$PREFIX/venv"
"$PREFIX/venv/bin/pip" install --upgrade pip
"$PREFIX/venv/bin/pip" install --extra-index-url "$INDEX" -r "$HERE/requirements-jetson.txt"
"$PREFIX/venv/bin/pip" install --no-deps "$REPO"

"$PREFIX/venv/bin/python" - <<'PY'
import onnxruntime as ort
providers = ort.get_available_providers()
print("onnxruntime", ort.__version__, "providers:", ", ".join(providers))
missing = {"TensorrtExecutionProvider", "CUDAExecutionProvider"} - set(providers)
if missing:
    raise SystemExit(f"install.sh: this onnxruntime lacks {sorted(missing)}: the CPU build was installed?")
PY

install -m 0644 "$HERE/omniunet.service" /etc/systemd/system/omniunet.service
# The service user runs the prebuild and the check from here (it may not read the checkout).
install -m 0755 "$HERE/prebuild_engine.sh" "$PREFIX/prebuild_engine.sh"
systemctl daemon-reload

if [[ -n $MODEL ]]; then
    install -o omniunet -g omniunet -m 0644 "$MODEL" "$SERVICE_MODEL"
    echo "building the engine of $SERVICE_MODEL and checking it (omniunet-check) as the omniunet user"
    if runuser -u omniunet -- env HOME=/var/lib/omniunet OMNIUNET_PREFIX="$PREFIX" \
        "$PREFIX/prebuild_engine.sh" "$SERVICE_MODEL"; then
        systemctl enable omniunet
        systemctl restart omniunet
        echo "installed into $PREFIX; $MODEL is fit to fly; omniunet.service enabled and started"
        exit 0
    fi
    # The model at the service's path is not fit: it must not be served, now or after a reboot.
    systemctl disable --now omniunet >/dev/null 2>&1 || true
    echo "install.sh: omniunet-check says $MODEL is NOT FIT to fly on this device:" \
        "omniunet.service is installed but NOT enabled (report in /var/cache/omniunet/reports/)" >&2
    exit 1
fi

echo "installed into $PREFIX. Next:"
echo "  cp omniunet_720x900.onnx /var/lib/omniunet/models/ && chown omniunet: /var/lib/omniunet/models/*"
echo "  $HERE/set_power_mode.sh 15W        # the paper's mode"
echo "  sudo -u omniunet $PREFIX/prebuild_engine.sh $SERVICE_MODEL && systemctl enable --now omniunet"
echo "  (prebuild_engine.sh exits 1 on 'not fit': then the unit is not enabled)"
