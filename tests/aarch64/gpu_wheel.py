"""A stand-in for NVIDIA's Jetson onnxruntime-gpu wheel, for scripts/test-aarch64-install.

``python -m tests.aarch64.gpu_wheel SRC.whl OUT_DIR [VERSION]`` rewrites PyPI's CPU-only
aarch64 ``onnxruntime`` wheel as ``onnxruntime_gpu-VERSION`` (default: the pin of
deploy/jetson/requirements-jetson.txt) in ``OUT_DIR/onnxruntime-gpu/`` (a folder pip reads
as a local index: ``--extra-index-url file://OUT_DIR``): the distribution renamed in its
metadata and RECORD, with the folder's index.html, and ``onnxruntime.get_available_providers()`` listing
TensorrtExecutionProvider and CUDAExecutionProvider before the real ones, as NVIDIA's build
does. Nothing else: a session asked for TensorRT or CUDA still gets the CPU (ONNX Runtime
falls back, and omniunet_edge refuses it as it would a provider that failed to load), so
install.sh's provider check passes and the real engine build fails: the "not fit" branch.
"""

from __future__ import annotations

import base64
import hashlib
import re
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PROVIDERS_STUB = '''
# --- omniunet-edge's test stand-in for NVIDIA's Jetson build (tests/aarch64/gpu_wheel.py) ---
_omniunet_stub_real_providers = get_available_providers


def get_available_providers():
    """NVIDIA's Jetson build lists TensorRT and CUDA first; this CPU build only claims them."""
    real = _omniunet_stub_real_providers()
    return ["TensorrtExecutionProvider", "CUDAExecutionProvider", *[p for p in real if p not in
            ("TensorrtExecutionProvider", "CUDAExecutionProvider")]]
'''


def pinned_version() -> str:
    text = (ROOT / "deploy" / "jetson" / "requirements-jetson.txt").read_text()
    m = re.search(r"^onnxruntime-gpu==(\S+)", text, re.M)
    assert m, "requirements-jetson.txt pins no onnxruntime-gpu"
    return m.group(1)


def _record_line(name: str, data: bytes) -> str:
    digest = base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=").decode()
    return f"{name},sha256={digest},{len(data)}"


def rewrite(src: Path, out_dir: Path, version: str | None = None) -> Path:
    version = version or pinned_version()
    src = Path(src)
    name, old_version, *tags = src.name[:-len(".whl")].split("-")
    assert name == "onnxruntime", src.name
    old_info, new_info = f"onnxruntime-{old_version}.dist-info", f"onnxruntime_gpu-{version}.dist-info"
    dest = Path(out_dir) / "onnxruntime-gpu" / "-".join(["onnxruntime_gpu", version, *tags])
    dest = dest.with_name(dest.name + ".whl")
    dest.parent.mkdir(parents=True, exist_ok=True)
    record = []
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dest, "w", zipfile.ZIP_DEFLATED) as zout:
        for item in zin.infolist():
            arc = item.filename
            if arc == f"{old_info}/RECORD":
                continue
            data = zin.read(item)
            if arc.startswith(old_info + "/"):
                arc = new_info + arc[len(old_info):]
                if arc.endswith("/METADATA"):
                    data = re.sub(rb"^Name: .*$", b"Name: onnxruntime-gpu", data, count=1, flags=re.M)
                    data = re.sub(rb"^Version: .*$", f"Version: {version}".encode(), data, count=1, flags=re.M)
            elif arc == "onnxruntime/__init__.py":
                data += PROVIDERS_STUB.encode()
            info = zipfile.ZipInfo(arc, item.date_time)
            info.external_attr = item.external_attr
            info.compress_type = zipfile.ZIP_DEFLATED
            zout.writestr(info, data)
            record.append(_record_line(arc, data))
        record.append(f"{new_info}/RECORD,,")
        zout.writestr(f"{new_info}/RECORD", "\n".join(record) + "\n")
    # pip reads a file: index's project folder through its index.html (PEP 503's page).
    (dest.parent / "index.html").write_text(f'<!DOCTYPE html><html><body><a href="{dest.name}">{dest.name}</a></body></html>\n')
    return dest


if __name__ == "__main__":
    print(rewrite(Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3] if len(sys.argv) > 3 else None))
