"""The exported network: ``ematch-jax export`` writes a jax.export artefact that a process importing only jax
and numpy runs, equal to the live model; its contract is checked. ``--format onnx``: an ONNX model that a process
importing only onnxruntime and numpy runs, equal to the live model within float32 rounding."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import need_package
from ematch_jax.cli import main


@pytest.mark.slow
def test_export_runs_without_the_model_code(tiny_model_dir, cached_predictors, tmp_path, capsys):
    from ematch_jax import load_exported
    from ematch_jax.errors import DataError
    from ematch_jax.eval.predictor import Predictor

    out = tmp_path / "flow.jaxexport"
    assert main(["export", "--checkpoint", str(tiny_model_dir), "--task", "flow", "--height", "40", "--width", "52",
                 "--out", str(out)]) == 0
    assert "for cpu, cuda" in capsys.readouterr().out
    contract = json.loads((tmp_path / "flow.jaxexport.json").read_text())
    assert contract["inputs"]["v0"] == [1, 40, 52, 15] and contract["output"]["shape"] == [1, 40, 52, 2]
    assert contract["platforms"] == ["cpu", "cuda"] and contract["model_config"]["tasks"]

    rng = np.random.default_rng(0)
    v0, v1 = (rng.normal(size=(1, 40, 52, 15)).astype(np.float32) for _ in range(2))
    np.savez(tmp_path / "in.npz", v0=v0, v1=v1)
    code = (
        "import sys, jax, numpy as np\n"
        f"exp = jax.export.deserialize(bytearray(open({str(out)!r}, 'rb').read()))\n"
        f"z = np.load({str(tmp_path / 'in.npz')!r})\n"
        f"np.save({str(tmp_path / 'out.npy')!r}, np.asarray(exp.call(z['v0'], z['v1'])))\n"
        "print(sorted(m for m in sys.modules if m.startswith('ematch')))\n"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "[]"  # nothing of ematch_jax was imported
    got = np.load(tmp_path / "out.npy")
    ref = Predictor.from_checkpoint(tiny_model_dir)(v0, v1, task="flow")["flow"]
    assert got.shape == (1, 40, 52, 2)
    # float32 rounding of a different compilation: within 1e-5 px + 1e-6 of the value (flows here reach ~20 px)
    np.testing.assert_allclose(got, ref, atol=1e-5, rtol=1e-6)

    fn = load_exported(out)
    np.testing.assert_array_equal(fn(v0, v1), got)
    with pytest.raises(DataError, match=r"v0 must be float \(1, 40, 52, 15\)"):
        fn(v0[:, :32], v1[:, :32])
    assert main(["export", "--checkpoint", str(tiny_model_dir), "--task", "flow", "--height", "0", "--width", "52",
                 "--out", str(out)]) == 1
    assert "--height, --width and --batch must be >= 1" in capsys.readouterr().err


# ------------------------------------------------------------------ ONNX (jax2onnx, onnxruntime: the test extra)
def need_onnx():
    """jax2onnx, onnx and onnxruntime (the ``onnx`` / ``test`` extras), as ``conftest.need_package``."""
    for module in ("onnx", "onnxruntime", "jax2onnx"):
        need_package(module, module)


@pytest.mark.quick
def test_onnx_format_without_the_converter_says_how_to_install(tiny_model_dir, tmp_path, capsys, monkeypatch):
    from ematch_jax.io import onnx_export

    monkeypatch.setattr(onnx_export, "onnx_unavailable_reason", lambda: "ONNX export needs jax2onnx (pip install "
                        "'ematch-jax[onnx]'): No module named 'jax2onnx'")
    assert main(["export", "--checkpoint", str(tiny_model_dir), "--task", "flow", "--height", "64", "--width", "96",
                 "--format", "onnx", "--out", str(tmp_path / "m.onnx")]) == 1
    assert "pip install 'ematch-jax[onnx]'" in capsys.readouterr().err
    assert not (tmp_path / "m.onnx").exists()


def test_onnx_plugins_lower_stack_and_tile():
    """The lax-level conversion with our plugins: JAX 0.10's ``stack`` / ``tile`` primitives, ``jnp.indices`` (a
    ``stack`` inside JAX), and ``jnp.maximum(float32, 0)`` kept float32 (jax2onnx's own jnp patch types it
    float64); exact against JAX in onnxruntime."""
    need_onnx()
    import jax
    import jax.numpy as jnp

    from ematch_jax.io.onnx_export import _session, convert_to_onnx

    def f(x, y):
        return (jax.lax.stack([x, y], axis=1), jax.lax.tile(x, (2, 3)),
                jnp.concatenate([jnp.maximum(x, 0), y], axis=0), jnp.indices((2, 3)).sum(0).astype(x.dtype) + x)

    spec = jax.ShapeDtypeStruct((2, 3), jnp.float32)
    proto = convert_to_onnx(f, [spec, spec], input_names=["x", "y"], output_names=["s", "t", "m", "i"])
    assert {"Tile", "Unsqueeze", "Concat"} <= {n.op_type for n in proto.graph.node}
    x, y = np.random.default_rng(0).normal(size=(2, 2, 3)).astype(np.float32)
    got = _session(proto).run(None, {"x": x, "y": y})
    for g, r in zip(got, f(x, y), strict=True):
        assert g.dtype == np.float32 and g.shape == r.shape
        np.testing.assert_array_equal(g, np.asarray(r))


@pytest.mark.slow
def test_onnx_export_runs_with_onnxruntime_alone(tiny_model_dir, cached_predictors, tmp_path, capsys):
    """``export --format onnx``: the ONNX model runs in a process that imports only onnxruntime and numpy, equal to
    the live model within float32 rounding; disparity with batch 2 through the library, its contract checked."""
    need_onnx()
    from ematch_jax.errors import DataError
    from ematch_jax.eval.predictor import Predictor
    from ematch_jax.io.onnx_export import check_onnx, export_onnx, load_onnx, write_onnx
    from ematch_jax.io.export import eval_forward
    from ematch_jax.io.model_dir import load_model

    out = tmp_path / "flow.onnx"
    assert main(["export", "--checkpoint", str(tiny_model_dir), "--task", "flow", "--height", "64", "--width", "96",
                 "--format", "onnx", "--out", str(out)]) == 0
    assert "as ONNX (opset 23, jax2onnx " in capsys.readouterr().out
    contract = json.loads((tmp_path / "flow.onnx.json").read_text())
    assert contract["format"] == "onnx" and contract["inputs"]["v0"] == [1, 64, 96, 15]
    assert contract["output"]["shape"] == [1, 64, 96, 2] and contract["model_config"]["tasks"]
    assert contract["check"]["ok"] and contract["check"]["max_abs_diff"] <= contract["check"]["tolerance"]

    rng = np.random.default_rng(1)
    v0, v1 = (rng.normal(size=(1, 64, 96, 15)).astype(np.float32) for _ in range(2))
    np.savez(tmp_path / "in.npz", v0=v0, v1=v1)
    code = (  # the README's lines
        "import sys, numpy as np, onnxruntime as ort\n"
        f"sess = ort.InferenceSession({str(out)!r}, providers=['CPUExecutionProvider'])\n"
        f"z = np.load({str(tmp_path / 'in.npz')!r})\n"
        "flow, = sess.run(None, {'v0': z['v0'], 'v1': z['v1']})\n"
        f"np.save({str(tmp_path / 'out.npy')!r}, flow)\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('ematch_jax', 'jax', 'jax2onnx')))\n"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "[]"  # neither ematch_jax nor jax was imported
    got = np.load(tmp_path / "out.npy")
    ref = Predictor.from_checkpoint(tiny_model_dir)(v0, v1, task="flow")["flow"]
    assert got.shape == (1, 64, 96, 2)
    # float32 rounding of other kernels (onnxruntime's): measured 3e-5 px where the flows reach ~50 px
    np.testing.assert_allclose(got, ref, atol=1e-4 + 2e-6 * np.abs(ref).max(), rtol=0)

    fn = load_onnx(out)
    np.testing.assert_array_equal(fn(v0, v1), got)
    with pytest.raises(DataError, match=r"v0 must be float \(1, 64, 96, 15\)"):
        fn(v0[:, :32], v1[:, :32])

    # disparity, batch 2, a size that is not a multiple of the stride (padded inside), through the library
    model, cfg = load_model(tiny_model_dir)
    proto, contract = export_onnx(model, cfg, task="disparity", height=40, width=52, batch=2)
    assert contract["output"]["shape"] == [2, 40, 52] and contract["onnx_names"]["output"] == "disparity"
    path = write_onnx(tmp_path / "disp.onnx", proto, contract)
    forward, _, _ = eval_forward(model, cfg, task="disparity", height=40, width=52, batch=2)
    d0, d1 = (rng.normal(size=(2, 40, 52, 15)).astype(np.float32) for _ in range(2))
    check = check_onnx(path, forward, d0, d1)
    assert check["ok"] and check["max_abs_diff"] <= 1e-4 + 2e-6 * check["max_abs_reference"], check
    assert load_onnx(path)(d0, d1).min() >= 0
