"""``benchmarks/train_synthetic.py``: a plain state_dict the export loads, weights that have
moved from their init, on frames made as the runtime makes them."""

from __future__ import annotations


import numpy as np
import pytest

torch = pytest.importorskip("torch")

from .scripts import load


@pytest.fixture(scope="module")
def ts():
    return load("train_synthetic")


def test_samples_are_the_runtimes_inputs_with_their_class_map(ts):
    from omniunet_edge.normalise import normalise
    from omniunet_edge.registration import Registrar
    from omniunet_edge.sample import SCENE_CLASSES, SMALL_RIG, synthetic_scene

    image, mods, labels = ts.scene_sample(SMALL_RIG, 5)
    assert image.shape == (1, 5, *SMALL_RIG.output_size) and labels.shape == SMALL_RIG.output_size
    reg = Registrar(SMALL_RIG)
    s = synthetic_scene(SMALL_RIG, 5, vary=True)
    np.testing.assert_array_equal(labels, reg.crop(s.labels))
    expected = normalise(reg.crop(s.rgb), reg.crop(s.depth), reg.register(s.thermal, s.depth.astype(np.float64)))
    np.testing.assert_array_equal(image, expected.image)
    np.testing.assert_array_equal(mods, expected.modalities)
    assert set(np.unique(labels)) <= set(SCENE_CLASSES.values())


def test_a_short_run_writes_a_checkpoint_the_export_loads(ts, tmp_path, capsys):
    from omniunet_export.checkpoint import load_checkpoint
    from omniunet_export.model import OmniUnetConfig
    from omniunet_export.weights import timm_state_dict

    from omniunet_edge.sample import SMALL_ARCHITECTURE

    out = tmp_path / "trained.pt"
    assert ts.main([str(out), "--small", "--steps", "12", "--scenes", "3"]) == 0
    assert "held-out pixel accuracy" in capsys.readouterr().out
    sd = torch.load(out, weights_only=True)
    init = timm_state_dict(OmniUnetConfig(**SMALL_ARCHITECTURE), 0)
    assert list(sd) == list(init)  # a plain state_dict, the model's keys in its order
    moved = [k for k in sd if sd[k].is_floating_point() and not torch.equal(sd[k], init[k])]
    assert len(moved) > len(sd) // 2
    # BatchNorm frozen: the init's statistics, its scale and shift trained
    stats = [k for k in sd if k.endswith(("running_mean", "running_var", "num_batches_tracked"))]
    assert stats and all(torch.equal(sd[k], init[k]) for k in stats)
    assert not torch.equal(sd["up1.conv.double_conv.1.weight"], init["up1.conv.double_conv.1.weight"])
    loaded = load_checkpoint(out).model
    assert loaded.cfg == OmniUnetConfig(**SMALL_ARCHITECTURE)


@pytest.mark.parametrize("argv, message", [(["--crop", "64"], "--crop: HxW"), (["--steps", "0"], "at least 1")])
def test_bad_arguments(ts, tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as exc:
        ts.main([str(tmp_path / "x.pt"), "--small", *argv])
    assert exc.value.code == 2 and message in capsys.readouterr().err


def test_the_voronoi_family_is_another_terrain(ts):
    """Seven terrain classes and void where there is no ground; seeded; not the runtime's
    scene family (other classes, other looks)."""
    from omniunet_bench.voronoi import voronoi_scene

    from omniunet_edge.sample import SCENE_CLASSES, SMALL_RIG

    a, b = voronoi_scene(SMALL_RIG, 3), voronoi_scene(SMALL_RIG, 3)
    assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.labels, b.labels)
    assert not np.array_equal(a.labels, voronoi_scene(SMALL_RIG, 4).labels)
    assert set(np.unique(a.labels)) <= set(range(8)) and np.all(a.depth[a.labels == 0] == 0)
    seen = set().union(*(np.unique(voronoi_scene(SMALL_RIG, s).labels) for s in range(6)))
    assert seen - set(SCENE_CLASSES.values())  # classes the runtime's scenes never draw
    image, mods, labels = ts.scene_sample(SMALL_RIG, 3, "voronoi")
    assert image.shape == (1, 5, *SMALL_RIG.output_size) and labels.shape == SMALL_RIG.output_size


def test_family_is_checked(ts, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        ts.main([str(tmp_path / "x.pt"), "--small", "--family", "perlin"])
    assert exc.value.code == 2 and "invalid choice: 'perlin'" in capsys.readouterr().err
