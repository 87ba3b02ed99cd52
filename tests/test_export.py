"""The exported network: ``ematch-jax export`` writes a jax.export artefact that a process importing only jax
and numpy runs, equal to the live model; its contract is checked."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from ematch_jax.cli import main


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
