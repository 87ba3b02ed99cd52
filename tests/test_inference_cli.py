"""Predictor, ``predict --voxels`` and ``import-official`` end to end (tiny model; one paper-size parity run)."""
from __future__ import annotations

import numpy as np
import pytest

from ematch_jax.cli import main
from ematch_jax.errors import DataError
from tests.conftest import official_fixture
from tests.test_checkpoint import random_model, random_params


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
    from ematch_jax.io.model_dir import save_model
    from ematch_jax.model import get_config

    cfg = get_config("tiny")
    return save_model(tmp_path_factory.mktemp("tiny") / "model", cfg, random_params(cfg, seed=3))


def _voxels(shape, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.standard_normal(shape).astype(np.float32) for _ in range(2)]


@pytest.mark.slow
def test_predictor_pads_crops_and_caches(tiny_dir):
    from ematch_jax.eval.predictor import Predictor

    p = Predictor.from_checkpoint(tiny_dir)
    v0, v1 = _voxels((2, 32, 64, 15))
    small = p(v0[:, :27, :45], v1[:, :27, :45], task="flow")["flow"]
    assert small.shape == (2, 27, 45, 2) and small.dtype == np.float32 and np.isfinite(small).all()
    # a zero-padded input of the padded size runs the very same executable (one compile in all)
    padded = [np.pad(v[:, :27, :45], ((0, 0), (0, 5), (0, 19), (0, 0))) for v in (v0, v1)]
    full = p(*padded, task="flow")["flow"]
    assert len(p._compiled) == 1
    np.testing.assert_array_equal(full[:, :27, :45], small)
    assert np.abs(small).max() > 0

    with pytest.raises(DataError, match="bins"):
        p(v0[..., :5], v1[..., :5], task="flow")
    with pytest.raises(DataError, match="NCHW"):
        p(v0.transpose(0, 3, 1, 2), v1.transpose(0, 3, 1, 2), task="flow")
    with pytest.raises(DataError, match="shape"):
        p(v0[0], v1[0], task="flow")
    with pytest.raises(DataError, match="differ"):
        p(v0, v1[:1], task="flow")
    bad = v0.copy()
    bad[0, 1, 2, 3] = np.nan
    with pytest.raises(DataError, match="non-finite"):
        p(bad, v1, task="flow")
    with pytest.raises(DataError, match="no 'flow' head"):
        Predictor(random_model(p.cfg.replace(tasks=("disparity",))), p.cfg.replace(tasks=("disparity",)))(
            v0, v1, task="flow")


@pytest.mark.slow
def test_predict_voxels_cli_x64(tiny_dir, tmp_path, capsys):
    import jax

    from ematch_jax.eval.predictor import Predictor
    from ematch_jax.model import get_config

    v0, v1 = _voxels((1, 40, 50, 15), seed=1)
    src = tmp_path / "in.npz"
    np.savez(src, v0=v0, v1=v1)
    out = tmp_path / "out.npz"
    assert main(["predict", "--checkpoint", str(tiny_dir), "--task", "disparity", "--voxels", str(src),
                 "--out", str(out), "--all-predictions", "--x64"]) == 0
    assert not jax.config.jax_enable_x64  # float64 only inside the predictor
    with np.load(out) as z:
        assert sorted(z.files) == ["disparity", "preds"]
        d, preds = z["disparity"], z["preds"]
    n = get_config("tiny").num_predictions
    assert d.shape == (1, 40, 50) and preds.shape == (n, 1, 40, 50)
    assert d.dtype == preds.dtype == np.float64
    np.testing.assert_array_equal(preds[-1], d)
    assert (d >= 0).all() and np.isfinite(preds).all()
    assert "disparity (1, 40, 50)" in capsys.readouterr().out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.npz", "out.npz"]  # no temporaries left
    # the float32 inference output agrees with the float64 run
    d32 = Predictor.from_checkpoint(tiny_dir)(v0, v1, task="disparity")["disparity"]
    assert d32.dtype == np.float32
    np.testing.assert_allclose(d32, d, atol=1e-3)


@pytest.mark.parametrize(
    "arrays, message",
    [
        (dict(v0=np.zeros((1, 32, 32, 15), np.float32)), "missing v1"),
        (dict(a=np.zeros(3)), "missing v0 and v1"),
        (dict(v0=np.zeros((1, 15, 32, 32), np.float32), v1=np.zeros((1, 15, 32, 32), np.float32)), "NCHW"),
        (dict(v0=np.full((1, 32, 32, 15), np.nan, np.float32), v1=np.zeros((1, 32, 32, 15), np.float32)), "non-finite"),
        (dict(v0=np.zeros((1, 32, 32, 15), np.float32), v1=np.zeros((1, 32, 64, 15), np.float32)), "differ in shape"),
    ],
)
def test_predict_bad_inputs(tiny_dir, tmp_path, capsys, arrays, message):
    src = tmp_path / "bad.npz"
    np.savez(src, **arrays)
    out = tmp_path / "out.npz"
    out.write_bytes(b"previous result")
    rc = main(["predict", "--checkpoint", str(tiny_dir), "--task", "flow", "--voxels", str(src), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 1 and message in err and str(src) in err and "Traceback" not in err
    assert out.read_bytes() == b"previous result"  # never damaged


def test_predict_mode_and_file_errors(tiny_dir, tmp_path, capsys):
    base = ["predict", "--checkpoint", str(tiny_dir), "--task", "flow", "--out", str(tmp_path / "o")]
    assert main(base) == 1
    assert "choose exactly one input" in capsys.readouterr().err
    assert main(base + ["--voxels", "a.npz", "--data", str(tmp_path)]) == 1
    assert "--voxels, --data" in capsys.readouterr().err
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    assert main(base + ["--voxels", str(tmp_path / "junk.npz")]) == 1
    err = capsys.readouterr().err
    assert "junk.npz: not an .npz archive" in err and "pickled" not in err  # (np.load's "pickled data")
    (tmp_path / "empty.npz").write_bytes(b"")
    assert main(base + ["--voxels", str(tmp_path / "empty.npz")]) == 1
    assert "the file is empty" in capsys.readouterr().err
    (tmp_path / "torn.npz").write_bytes(b"PK\x03\x04 torn")
    assert main(base + ["--voxels", str(tmp_path / "torn.npz")]) == 1
    assert "torn.npz: cannot read as .npz" in capsys.readouterr().err
    (tmp_path / "dir.npz").mkdir()
    assert main(base + ["--voxels", str(tmp_path / "dir.npz")]) == 1
    assert "dir.npz: is a folder" in capsys.readouterr().err
    assert main(base + ["--voxels", str(tmp_path / "none.npz")]) == 1
    assert "no such file" in capsys.readouterr().err
    np.savez(tmp_path / "ok.npz", v0=np.zeros((1, 32, 32, 15), np.float32), v1=np.zeros((1, 32, 32, 15), np.float32))
    assert main(["predict", "--checkpoint", str(tmp_path / "nomodel"), "--task", "flow", "--voxels",
                 str(tmp_path / "ok.npz"), "--out", str(tmp_path / "o.npz")]) == 1
    assert "no such model directory" in capsys.readouterr().err


@pytest.mark.quick
def test_import_official_errors(tmp_path, capsys):
    (tmp_path / "x.pth").write_bytes(b"nope")
    assert main(["import-official", str(tmp_path / "x.pth"), str(tmp_path / "out")]) == 1
    assert "not a PyTorch checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
    weights = official_fixture("weights.pth")
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "f").write_text("x")
    assert main(["import-official", str(weights), str(tmp_path / "busy")]) == 1
    assert "--force" in capsys.readouterr().err
    assert main(["import-official", str(weights), str(tmp_path / "o2"), "--tasks", "flow,stereo"]) == 1
    assert "--tasks" in capsys.readouterr().err
    assert main(["import-official", str(tmp_path / "busy"), str(tmp_path / "o3")]) == 1
    err = capsys.readouterr().err
    assert "busy: is a folder, expected a .pth file" in err and "no such file" not in err


def test_import_official_flow_only(tmp_path, capsys):
    from ematch_jax.io.model_dir import read_config

    out = tmp_path / "flow"
    assert main(["import-official", str(official_fixture("weights.pth")), str(out), "--tasks", "flow"]) == 0
    text = capsys.readouterr().out
    assert "201 tensors" in text and "6,720,904 parameters" in text
    cfg, meta = read_config(out)
    assert cfg.tasks == ("flow",) and cfg.compat == "official" and meta["step"] == 0
    assert len(meta["source_sha256"]) == 64


@pytest.mark.slow
def test_official_weights_reproduce_release(tmp_path, parity_npz, capsys):
    """import-official of the fixture + predict --voxels reproduce the released network's flow."""
    model = tmp_path / "official"
    assert main(["import-official", str(official_fixture("weights.pth")), str(model)]) == 0
    assert "9,215,368 parameters" in capsys.readouterr().out
    src = tmp_path / "in.npz"
    np.savez(src, v0=parity_npz["flow_v0"].transpose(0, 2, 3, 1), v1=parity_npz["flow_v1"].transpose(0, 2, 3, 1))
    out = tmp_path / "flow.npz"
    assert main(["predict", "--checkpoint", str(model), "--task", "flow", "--voxels", str(src), "--out", str(out)]) == 0
    with np.load(out) as z:
        flow = z["flow"]
    want = parity_npz["flow_eval"].transpose(0, 2, 3, 1)
    assert flow.shape == want.shape == (2, 64, 96, 2)
    assert np.abs(want).max() > 10  # a non-trivial reference
    np.testing.assert_allclose(flow, want, atol=1e-2, rtol=0)


def test_import_official_names_bad_tensors(tmp_path, capsys):
    """A release-format file with a missing, an extra and a mis-shaped tensor: every one is named."""
    from ematch_jax.io.torch_pth import load_state_dict
    from tests.test_torch_pth import T, write_pth

    sd = load_state_dict(official_fixture("weights.pth"))
    del sd["fpn.smooth2.bias"]
    sd["backbone.extra.weight"] = np.ones((3,), np.float16)
    sd["upsampler.2.bias"] = np.zeros((143,), np.float16)
    storages = {str(i): ("HalfStorage", v.reshape(-1)) for i, v in enumerate(sd.values())}
    records = {k: T(str(i), v.shape) for i, (k, v) in enumerate(sd.items())}
    path = write_pth(tmp_path / "bad.pth", {"model": records}, storages)
    assert main(["import-official", str(path), str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    for name in ("fpn.smooth2.bias", "backbone.extra.weight", "upsampler.2.bias", str(path)):
        assert name in err, name
    assert not (tmp_path / "out").exists()


def _write_release_like(tmp_path, name, sd):
    from tests.test_torch_pth import T, write_pth

    storages = {str(i): ("HalfStorage", v.reshape(-1)) for i, v in enumerate(sd.values())}
    records = {k: T(str(i), v.shape) for i, (k, v) in enumerate(sd.items())}
    return write_pth(tmp_path / name, {"model": records}, storages)


def test_import_official_expected_shapes_come_from_the_network(tmp_path, capsys):
    """One mis-shaped tensor that the configuration is inferred from (``backbone.conv2.weight`` gives the
    feature width): the error names that tensor with the released network's shape, not the dozens of others
    that then disagree with a width read from it. A self-consistent file of another size imports, with a note."""
    from ematch_jax.io.torch_pth import load_state_dict

    sd = {k: v.astype(np.float16) for k, v in load_state_dict(official_fixture("weights.pth")).items()}
    good = sd["backbone.conv2.weight"].shape
    bad = dict(sd)
    bad["backbone.conv2.weight"] = np.zeros((good[0] + 8,) + good[1:], np.float16)
    path = _write_release_like(tmp_path, "bad.pth", bad)
    assert main(["import-official", str(path), str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    assert f"backbone.conv2.weight: expected {tuple(good)}, got {(good[0] + 8,) + tuple(good[1:])}" in err, err
    assert "mis-shaped 1 tensor(s)" in err and "released network" in err
    assert not (tmp_path / "out").exists()

    # 4 input channels per group: a consistent 20-bin network, not the release's 15
    wide = dict(sd)
    w = sd["backbone.conv1.weight"]
    wide["backbone.conv1.weight"] = np.concatenate([w, w[:, :1]], axis=1)
    path = _write_release_like(tmp_path, "wide.pth", wide)
    assert main(["import-official", str(path), str(tmp_path / "wide")]) == 0
    err = capsys.readouterr().err
    assert "not the released network's configuration: bins=20 (release: 15)" in err, err
