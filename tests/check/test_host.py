"""Host, the paper's figure and memory, on fake device trees and nvidia-smi text (no Jetson
or GPU here); without the benchmark package too."""

from __future__ import annotations

import sys

import pytest

from omniunet_edge.check import host


def fake_root(tmp_path, model: str | None, cpu="Cortex"):
    (tmp_path / "proc").mkdir()
    (tmp_path / "proc" / "cpuinfo").write_text(f"processor\t: 0\nmodel name\t: {cpu}\nprocessor\t: 1\n")
    if model is not None:
        (tmp_path / "proc" / "device-tree").mkdir()
        (tmp_path / "proc" / "device-tree" / "model").write_bytes(model.encode() + b"\x00")
    return tmp_path


def test_jetson_orin_nano_gets_the_papers_673_ms(tmp_path):
    root = fake_root(tmp_path, "NVIDIA Jetson Orin Nano Engineering Reference Developer Kit Super")
    h = host.detect_host(root, gpu_name=lambda: pytest.fail("a Jetson's GPU is named by its device tree"))
    assert h["jetson_model"].startswith("NVIDIA Jetson Orin Nano") and h["gpu_name"] is None
    paper = host.paper_figure(h, (720, 900))
    assert paper["profile"] == "orin" and paper["paper_ms"] == 673.0 and paper["comparable"]
    small = host.paper_figure(h, (72, 104))
    assert not small["comparable"] and "not comparable" in small["note"]


def test_rtx_2070_gets_137_5_ms_and_others_none(tmp_path):
    root = fake_root(tmp_path, None, cpu="Intel(R) Core(TM) i7")
    h = host.detect_host(root, gpu_name="NVIDIA GeForce RTX 2070")
    assert h["gpu_name"] == "NVIDIA GeForce RTX 2070" and h["cpu_model"] == "Intel(R) Core(TM) i7"
    assert h["cpu_count"] == 2
    assert host.paper_figure(h, (720, 900))["paper_ms"] == 137.5
    other = host.detect_host(root, gpu_name=lambda: None)
    assert host.paper_figure(other, (720, 900)) is None
    assert host.detect_host(root, gpu_name="")["gpu_name"] is None


def test_the_papers_figures_have_one_owner():
    """The package data holds them; the benchmark's profiles take them from there and their
    own files repeat none of it."""
    import json
    from importlib import resources

    devices = host.paper_devices()
    assert {k: v["paper_ms"] for k, v in devices.items()} == {"orin": 673.0, "rtx2070": 137.5}
    assert host.paper_size() == (720, 900)
    pytest.importorskip("omniunet_bench")
    from omniunet_bench.profiles import load_profile

    for name, d in devices.items():
        p = load_profile(name)
        assert (p.title, p.kind, p.match, p.paper_ms, p.paper_note) == (
            d["title"], d["kind"], d["match"], d["paper_ms"], d["paper_note"])
        own = json.loads(resources.files("omniunet_bench").joinpath("profiles", f"{name}.json").read_text())
        assert not set(own) & set(d)


def test_without_the_benchmark_package(tmp_path, monkeypatch):
    """The runtime install (a Jetson) has no omniunet_bench: the check needs none of it."""
    monkeypatch.setitem(sys.modules, "omniunet_bench", None)
    monkeypatch.setitem(sys.modules, "omniunet_bench.host", None)
    monkeypatch.setitem(sys.modules, "omniunet_bench.profiles", None)
    root = fake_root(tmp_path, "NVIDIA Jetson Orin Nano Developer Kit")
    h = host.detect_host(root, gpu_name=lambda: None)
    assert "Orin Nano" in h["jetson_model"] and host.paper_figure(h, (720, 900))["paper_ms"] == 673.0


def test_nvidia_smi_text():
    assert host.gpu_name_from_smi("NVIDIA GeForce RTX 2070\n") == "NVIDIA GeForce RTX 2070"
    assert host.gpu_name_from_smi("") is None and host.gpu_name_from_smi(None) is None
    text = "1234, 812\n999, 100\n1234, 16\ngarbage\n"
    assert host.gpu_memory_from_smi(text, 1234) == 828.0
    assert host.gpu_memory_from_smi(text, 42) is None
    assert host.gpu_memory_from_smi(None, 1234) is None


def test_this_machine():
    from omniunet_edge.memory import peak_rss_mb

    assert peak_rss_mb() > 10
    v = host.versions()
    assert v["onnxruntime"] and v["omniunet_edge"] and v["python"]
    mb, how = host.gpu_memory_mb()
    assert (mb is None) == ("not" in how)


def _cpuinfo(tmp_path, text):
    (tmp_path / "proc").mkdir(exist_ok=True)
    (tmp_path / "proc/cpuinfo").write_text(text)
    return tmp_path


@pytest.mark.parametrize("flags,vnni,kernels", [
    ("fpu sse2 avx2 avx512f avx512bw", False, "x86 AVX-512 without VNNI"),
    ("fpu avx2 avx512f avx512_vnni avx512_bf16 amx_tile amx_bf16", True, "x86 AVX-512 with AVX-512 VNNI, AMX"),
    ("fpu avx2 avx_vnni", True, "x86 AVX2 with AVX-VNNI"),
    ("fpu sse2 avx2", False, "x86 AVX2 without VNNI"),
])
def test_cpu_features_name_the_int8_kernels(tmp_path, flags, vnni, kernels):
    root = _cpuinfo(tmp_path, f"processor\t: 0\nflags\t\t: {flags}\n\nprocessor\t: 1\nflags\t\t: {flags}\n")
    got = host.cpu_features(root, machine="x86_64")
    assert got["vnni"] is vnni and got["int8_kernels"] == kernels
    assert got["amx"] is ("amx_tile" in flags) and got["bf16"] is ("avx512_bf16" in flags)


def test_cpu_features_arm_and_unreadable(tmp_path):
    root = _cpuinfo(tmp_path, "processor\t: 0\nFeatures\t: fp asimd asimddp i8mm\n")
    got = host.cpu_features(root, machine="aarch64")
    assert got["vnni"] and got["int8_kernels"] == "ARM NEON with dot product and I8MM" and got["flags"] == ["asimd", "asimddp", "i8mm"]
    got = host.cpu_features(tmp_path / "nowhere", machine="x86_64")
    assert got["flags"] == [] and "not readable" in got["int8_kernels"]
