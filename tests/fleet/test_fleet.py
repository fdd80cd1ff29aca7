"""The fleet wing on a real local Ray instance (2 CPUs, started once for this module, loopback
only), real workers and Segmenters, real bags and folders: every output equals the
one-machine replay's (``omniunet-segment``), a worker killed mid-input costs a retry and
nothing else, a re-run skips what is complete and redoes what is not, a damaged bag is
reported while the campaign goes on, and the pooled metrics are those of one set holding
every image. Nothing here waits on a clock: the kill is made while the worker waits for the
driver's acknowledgement of its input's first frame."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import signal

import cv2
import numpy as np
import pytest

if importlib.util.find_spec("ray") is None or importlib.util.find_spec("rosbags") is None:
    pytest.skip("the fleet tests need Ray and rosbags: pip install '.[fleet,replay]'", allow_module_level=True)

from omniunet_edge.cli import eval as eval_cli  # noqa: E402
from omniunet_edge.cli import fleet as fleet_cli  # noqa: E402
from omniunet_edge.cli import segment as segment_cli  # noqa: E402
from omniunet_edge.ros import messages as rm  # noqa: E402

from ..replay.test_bag import COLOURED, RAW, read_bag, scenes, write_bag  # noqa: E402
from ..replay.test_folder import baseprod_frame, raw_folder  # noqa: E402

BAGS = {"bag0": "sqlite3", "bag1": "mcap", "bag2": "sqlite3"}
SETTINGS = {"device": "cpu", "threads": 1}
#: The library tests' workers reserve half a CPU each, so the module's pool (2) and a test's
#: own (1) fit the instance's 2 CPUs together.
HALF = 0.5
OPTIONS = {"modalities": ["rgb", "depth", "thermal"], "figures": False, "salvage": False, "max_damaged": None}


@pytest.fixture(scope="module")
def cluster():
    from omniunet_edge.fleet.cluster import connect

    c = connect(None, num_cpus=2)
    yield c
    c.shutdown()


@pytest.fixture(scope="module")
def pool(cluster, small_onnx):
    from omniunet_edge.fleet.pool import Pool

    p = Pool(small_onnx, SETTINGS, 2, cpus_per_worker=HALF)
    yield p
    p.close()


@pytest.fixture(scope="module")
def campaign_in(tmp_path_factory):
    """Three small bags, one damaged bag (its sqlite file cut short) and one raw frame folder
    (4 frames: one without thermal, one a corrupt PNG)."""
    root = tmp_path_factory.mktemp("campaign") / "in"
    root.mkdir()
    for name, storage in BAGS.items():
        write_bag(root / name, storage, scenes(3))
    write_bag(root / "broken", "sqlite3", scenes(3))
    db = root / "broken" / "broken.db3"
    db.write_bytes(db.read_bytes()[:5000])
    raw_folder(root / "frames", n=4)
    return root


@pytest.fixture(scope="module")
def reference(campaign_in, small_onnx, tmp_path_factory):
    """Each good input through the single-process replay, omniunet-segment."""
    out = tmp_path_factory.mktemp("reference")
    for name in BAGS:
        assert segment_cli.main(["--model", str(small_onnx), "--device", "cpu", "--no-progress",
                                 "--bag", str(campaign_in / name), "-o", str(out / name)]) == 0
    assert segment_cli.main(["--model", str(small_onnx), "--device", "cpu", "--no-progress",
                             "--frames", str(campaign_in / "frames"), "-o", str(out / "frames")]) == 0
    return out


def assert_same_bag(got, want) -> None:
    a, b = read_bag(got), read_bag(want)
    assert set(a) == set(b)
    for topic in (RAW, COLOURED):
        assert [t for t, _ in a[topic]] == [t for t, _ in b[topic]] and a[topic]
        for (_, m1), (_, m2) in zip(a[topic], b[topic]):
            assert np.array_equal(rm.image_to_array(m1), rm.image_to_array(m2))


def assert_same_folder(got, want) -> None:
    names = sorted(p.name for p in want.iterdir())
    assert sorted(p.name for p in got.iterdir()) == names
    for n in names:
        if n.endswith(".png"):
            assert np.array_equal(cv2.imread(str(got / n)), cv2.imread(str(want / n))), n
    s1, s2 = (json.loads((d / "summary.json").read_text()) for d in (got, want))
    strip = [{k: r.get(k) for k in ("id", "error", "flags", "modalities", "class_fractions")} for r in s1["per_frame"]]
    assert strip == [{k: r.get(k) for k in ("id", "error", "flags", "modalities", "class_fractions")}
                     for r in s2["per_frame"]]
    assert {k: s1[k] for k in ("frames", "segmented", "skipped", "complete", "source")} == \
        {k: s2[k] for k in ("frames", "segmented", "skipped", "complete", "source")}


def assert_same_outputs(out, reference, names) -> None:
    for name in names:
        (assert_same_folder if name == "frames" else assert_same_bag)(out / name, reference / name)


def _descendants(root: int) -> set[int]:
    parent = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                parent[int(d)] = int(open(f"/proc/{d}/stat").read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                pass
    found, frontier = set(), {root}
    while frontier:
        frontier = {p for p, pp in parent.items() if pp in frontier} - found
        found |= frontier
    return found


def _listening(pids: set[int]) -> list[str]:
    """Local addresses (hex, as /proc/net has them) of the TCP sockets ``pids`` listen on."""
    inodes = set()
    for pid in pids:
        try:
            for fd in os.listdir(f"/proc/{pid}/fd"):
                link = os.readlink(f"/proc/{pid}/fd/{fd}")
                if link.startswith("socket:["):
                    inodes.add(link[8:-1])
        except OSError:
            pass
    out = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in open(table).read().splitlines()[1:]:
            f = line.split()
            if f[3] == "0A" and f[9] in inodes:  # LISTEN
                out.append(f[1])
    return out


def test_the_local_instance_listens_on_loopback_only(cluster):
    addrs = _listening(_descendants(os.getpid()) | {os.getpid()})
    loopback = ("0100007F:", "00000000000000000000000001000000:", "0000000000000000FFFF00000100007F:")  # v4, ::1, v4-mapped
    assert addrs and all(a.startswith(loopback) for a in addrs), addrs
    assert cluster.embedded and os.environ.get("RAY_AUTH_MODE") == "token"


def test_a_campaign_equals_the_single_process_replay_and_a_damaged_bag_is_reported(
        cluster, campaign_in, reference, small_onnx, tmp_path, capsys):
    out = tmp_path / "out"
    rc = fleet_cli.main(["relabel", str(campaign_in), "-o", str(out), "--model", str(small_onnx), "--device", "cpu",
                         "--workers", "2", "--no-progress"])  # before the module's pool holds a CPU
    captured = capsys.readouterr()
    assert rc == 1, captured.err
    s = json.loads((out / "campaign.json").read_text())
    by = {r["name"]: r for r in s["inputs"]}
    assert set(by) == {*BAGS, "broken", "frames"} and s["complete"] and s["exit_status"] == 1
    assert by["broken"]["status"] == "damaged" and "broken" in by["broken"]["error"]
    assert "broken" in captured.err and "damaged" in captured.err
    assert all(by[n]["status"] == "ok" for n in (*BAGS, "frames"))
    assert [by[n]["counts"]["segmented"] for n in BAGS] == [3, 3, 3]
    assert (by["frames"]["counts"]["segmented"], by["frames"]["counts"]["skipped"]) == (3, 1)
    assert s["totals"]["segmented"] == 12 and s["model_sha256"] == by["bag0"]["model_sha256"]
    assert sum(by["bag0"]["class_pixels"].values()) == 3 * 72 * 104
    assert not (out / "broken").exists() and not (out / ".fleet" / "partial").exists()
    assert_same_outputs(out, reference, [*BAGS, "frames"])
    assert cv2.imread(str(out / "campaign.png")) is not None


def test_a_worker_killed_mid_input_costs_a_retry_and_nothing_else(pool, campaign_in, reference, small_onnx,
                                                                  tmp_path):
    from omniunet_edge.fleet.campaign import relabel
    from omniunet_edge.fleet.inputs import expand

    inputs, _ = expand([campaign_in / n for n in (*BAGS, "frames")])
    killed = []

    def on_event(ev):
        # bag1's first frame is written; its worker waits for this acknowledgement.
        if ev["event"] == "frame" and ev["name"] == "bag1" and ev["done"] == 1 and not killed:
            os.kill(ev["pid"], signal.SIGKILL)
            killed.append(ev["pid"])

    s = relabel(inputs, tmp_path / "out", small_onnx, pool, options=OPTIONS, on_event=on_event)
    by = {r["name"]: r for r in s["inputs"]}
    assert killed and s["exit_status"] == 0
    assert by["bag1"]["attempts"] == 2 and by["bag1"]["workers"][0].endswith(f":{killed[0]}")
    assert by["bag1"]["pid"] != killed[0]
    assert all(by[n]["attempts"] == 1 for n in ("bag0", "bag2", "frames"))
    assert not (tmp_path / "out" / ".fleet" / "partial").exists()
    assert_same_outputs(tmp_path / "out", reference, [*BAGS, "frames"])


def test_a_rerun_skips_complete_inputs_and_redoes_a_partial_one(pool, campaign_in, reference, small_onnx, tmp_path):
    from omniunet_edge.fleet.campaign import relabel
    from omniunet_edge.fleet.inputs import expand

    out = tmp_path / "out"
    inputs, _ = expand([campaign_in / "bag0", campaign_in / "frames"])
    relabel(inputs, out, small_onnx, pool, options=OPTIONS)
    before = {p: p.stat().st_mtime_ns for p in (out / "bag0").rglob("*")}
    # "frames" stopped between its rename and its record, a map lost; a dead attempt's folder left
    (out / ".fleet" / "inputs" / "frames.json").unlink()
    (out / "frames" / "f000.png").unlink()
    (out / ".fleet" / "partial" / "dead" / "frames").mkdir(parents=True)
    starts = []
    s = relabel(inputs, out, small_onnx, pool, options=OPTIONS,
                on_event=lambda ev: starts.append(ev["name"]) if ev["event"] == "start" else None)
    by = {r["name"]: r for r in s["inputs"]}
    assert starts == ["frames"] and by["bag0"]["reused"] and not by["frames"]["reused"]
    assert s["totals"]["reused"] == 1 and s["exit_status"] == 0
    assert {p: p.stat().st_mtime_ns for p in (out / "bag0").rglob("*")} == before
    assert not (out / ".fleet" / "partial").exists()
    assert_same_outputs(out, reference, ["bag0", "frames"])
    # another model: nothing is reused
    other = tmp_path / "other.onnx"
    shutil.copyfile(small_onnx, other)
    with open(other, "ab") as f:
        f.write(b"\x32\x01x")  # ModelProto.doc_string = "x" (field 6): another sha256, the same graph
    from omniunet_edge.fleet.pool import Pool

    p2 = Pool(other, SETTINGS, 1, cpus_per_worker=HALF)
    try:
        s = relabel(inputs, out, other, p2, options=OPTIONS)
    finally:
        p2.close()
    assert s["totals"]["reused"] == 0 and s["exit_status"] == 0


def test_ctrl_c_leaves_only_whole_outputs(cluster, campaign_in, small_onnx, tmp_path):
    from omniunet_edge.fleet.campaign import relabel
    from omniunet_edge.fleet.inputs import expand
    from omniunet_edge.fleet.pool import Pool

    inputs, _ = expand([campaign_in / n for n in (*BAGS, "frames")])
    p = Pool(small_onnx, SETTINGS, 1, cpus_per_worker=HALF)
    seen = []

    def interrupt(ev):  # Ctrl-C lands in the driver while bag1 is mid-way
        seen.append(ev)
        if ev["event"] == "frame" and ev["name"] == "bag1":
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        relabel(inputs, tmp_path / "out", small_onnx, p, options=OPTIONS, on_event=interrupt)
    s = json.loads((tmp_path / "out" / "campaign.json").read_text())
    assert not s["complete"] and not (tmp_path / "out" / ".fleet" / "partial").exists()
    done = [r["name"] for r in s["inputs"] if r["status"] == "ok"]
    assert done == ["bag0"] and sorted(p.name for p in (tmp_path / "out").iterdir()) == [".fleet", "bag0",
                                                                                        "campaign.json"]
    assert (tmp_path / "out" / ".fleet" / "inputs" / "bag0.json").is_file()


def flat(d, prefix=""):
    """A nested dict of figures as {"a/b/c": value} (pytest.approx compares flat mappings)."""
    out = {}
    for k, v in d.items():
        out.update(flat(v, f"{prefix}{k}/") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def labelled_set(root, seeds):
    rng = np.random.default_rng(sum(seeds))
    (root / "masks").mkdir(parents=True)
    for s in seeds:
        rgb, _, _ = baseprod_frame(root, f"{s:04d}", s)
        cv2.imwrite(str(root / "masks" / f"{s:04d}_mask.png"), rng.integers(0, 8, rgb.shape[:2], dtype=np.uint8))


def test_eval_pooled_metrics_are_one_set_of_all_images(cluster, small_onnx, tmp_path, capsys):
    labelled_set(tmp_path / "a", [0, 1])
    labelled_set(tmp_path / "b", [2, 3])
    labelled_set(tmp_path / "ab", [0, 1])
    labelled_set(tmp_path / "ab_b", [2, 3])
    for f in (tmp_path / "ab_b").rglob("*.*"):  # ab: every image of a and b
        dest = tmp_path / "ab" / f.relative_to(tmp_path / "ab_b")
        shutil.copyfile(f, dest)
    rc = fleet_cli.main(["eval", "--model", str(small_onnx), "--data", str(tmp_path / "a"), str(tmp_path / "b"),
                         "--json", str(tmp_path / "fleet.json"), "--device", "cpu", "--workers", "1", "--no-progress"])
    assert rc == 0, capsys.readouterr().err
    got = json.loads((tmp_path / "fleet.json").read_text())
    single = {}
    for name in ("a", "b", "ab"):
        assert eval_cli.main(["--model", str(small_onnx), "--data", str(tmp_path / name), "--device", "cpu",
                              "--json", str(tmp_path / f"{name}.json"), "--confusion", str(tmp_path / f"{name}.png"),
                              "--no-progress"]) == 0
        single[name] = json.loads((tmp_path / f"{name}.json").read_text())
    for name in ("a", "b"):
        assert flat(got["sets"][name]["readings"]) == pytest.approx(flat(single[name]["readings"]))
    assert flat(got["pooled"]["readings"]) == pytest.approx(flat(single["ab"]["readings"]))
    assert got["pooled"]["confusion"] == single["ab"]["confusion"] and got["pooled"]["images"] == 4


def _video_frames(path) -> int:
    cap = cv2.VideoCapture(str(path))
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    return n


def test_video_per_input_as_the_single_process_replay_writes_it(pool, campaign_in, small_onnx, tmp_path):
    """--video: each input's side-by-side figures as OUT/<name>.mp4, the frames omniunet-segment
    --video writes for it; renamed into place with the output, reused by a re-run."""
    from omniunet_edge.fleet.campaign import relabel
    from omniunet_edge.fleet.inputs import expand

    out = tmp_path / "out"
    inputs, _ = expand([campaign_in / "bag0", campaign_in / "frames"])
    options = {**OPTIONS, "video": True, "fps": 5.0}
    s = relabel(inputs, out, small_onnx, pool, options=options)
    assert s["exit_status"] == 0
    for name in ("bag0", "frames"):
        ref = tmp_path / f"ref_{name}.mp4"
        source = ["--bag" if name == "bag0" else "--frames", str(campaign_in / name)]
        assert segment_cli.main(["--model", str(small_onnx), "--device", "cpu", "--no-progress", *source,
                                 "-o", str(tmp_path / f"ref_{name}"), "--video", str(ref), "--fps", "5"]) == 0
        assert _video_frames(out / f"{name}.mp4") == _video_frames(ref) == 3
    assert not list((out / ".fleet").rglob("*.mp4"))
    again = relabel(inputs, out, small_onnx, pool, options=options)
    assert again["totals"]["reused"] == 2
    (out / "frames.mp4").unlink()  # a lost video: that input is redone
    again = relabel(inputs, out, small_onnx, pool, options=options)
    assert again["totals"]["reused"] == 1 and _video_frames(out / "frames.mp4") == 3
