"""Model directories: save / load round trip, overwrite safety, clear errors."""
from __future__ import annotations

import json

import numpy as np
import pytest

from ematch_jax.errors import CheckpointError


def random_params(cfg, seed: int = 0) -> dict:
    """Plausible random parameters for ``cfg`` without running the (slow, eager) initialisers:
    shapes from ``nnx.eval_shape``, values ~ N(0, 1/fan_in), norm scales 1, biases small."""
    from flax import nnx

    from ematch_jax.io.model_dir import flatten_params
    from ematch_jax.model import EMatch

    abstract = nnx.eval_shape(lambda: EMatch(cfg, rngs=nnx.Rngs(0)))
    target = nnx.to_pure_dict(nnx.state(abstract))
    rng = np.random.default_rng(seed)

    def fill(tree, prefix=""):
        out = {}
        for k, v in tree.items():
            if isinstance(v, dict):
                out[k] = fill(v, f"{prefix}{k}/")
            elif str(k) == "scale":
                out[k] = np.ones(v.shape, v.dtype)
            elif str(k) == "bias" or len(v.shape) < 2:
                out[k] = (0.01 * rng.standard_normal(v.shape)).astype(v.dtype)
            else:
                fan_in = int(np.prod(v.shape[:-1]))
                out[k] = (rng.standard_normal(v.shape) / np.sqrt(fan_in)).astype(v.dtype)
        return out

    params = fill(target)
    assert flatten_params(params).keys() == flatten_params(target).keys()
    return params


def random_model(cfg, seed: int = 0):
    from ematch_jax.io.model_dir import build_model

    return build_model(cfg, random_params(cfg, seed))


@pytest.fixture(scope="module")
def tiny():
    from ematch_jax.model import get_config

    cfg = get_config("tiny")
    return cfg, random_params(cfg)


def _flat_np(tree):
    from ematch_jax.io.model_dir import flatten_params

    return {k: np.asarray(v) for k, v in flatten_params(tree).items()}


def test_round_trip(tmp_path, tiny):
    from flax import nnx

    from ematch_jax.io.model_dir import is_model_directory, load_model, load_params, read_config, save_model
    from ematch_jax.model import count_params

    cfg, params = tiny
    d = save_model(tmp_path / "m", cfg, params, {"source": tmp_path / "x.pth", "step": np.int64(7)})
    assert is_model_directory(d)
    doc = json.loads((d / "config.json").read_text())
    assert doc["config"] == cfg.to_dict() and doc["num_parameters"] == count_params(params)
    cfg2, meta = read_config(d)
    assert cfg2 == cfg and meta == {"source": str(tmp_path / "x.pth"), "step": 7}

    model, cfg3 = load_model(d)
    assert cfg3 == cfg
    want = _flat_np(params)
    got = _flat_np(nnx.to_pure_dict(nnx.state(model)))
    assert got.keys() == want.keys()
    for k in want:
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)
        assert got[k].dtype == np.float32
    raw = _flat_np(load_params(d))
    assert raw.keys() == want.keys() and all(np.array_equal(raw[k], want[k]) for k in want)

    # saving again over a model directory replaces it whole; nothing temporary is left behind
    save_model(d, cfg, random_params(cfg, seed=1), {"step": 8})
    assert read_config(d)[1] == {"step": 8}
    k0 = max(want, key=lambda k: want[k].size)
    assert not np.array_equal(_flat_np(load_params(d))[k0], want[k0])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]
    with pytest.raises(CheckpointError, match="already exists"):
        save_model(d, cfg, params, overwrite=False)


def test_float64_load(tmp_path, tiny):
    import jax
    from flax import nnx

    from ematch_jax.io.model_dir import load_model, save_model

    cfg, params = tiny
    d = save_model(tmp_path / "m", cfg, params)
    with jax.enable_x64(True):
        model, cfg64 = load_model(d, dtype="float64")
        leaves = jax.tree.leaves(nnx.state(model))
    assert cfg64.dtype == "float64" and all(x.dtype == np.float64 for x in leaves)


@pytest.mark.quick
def test_refuses_to_clobber_other_folders_and_bad_params(tmp_path, tiny):
    from ematch_jax.io.model_dir import save_model

    cfg, params = tiny
    other = tmp_path / "notes"
    other.mkdir()
    (other / "keep.txt").write_text("precious")
    with pytest.raises(CheckpointError, match="not a model directory"):
        save_model(other, cfg, params)
    assert (other / "keep.txt").read_text() == "precious"

    import copy

    bad = copy.deepcopy(params)
    node = bad
    while isinstance(node, dict):
        parent, key = node, next(iter(node))
        node = node[key]
    parent[key] = np.full_like(node, np.nan)
    with pytest.raises(CheckpointError, match="non-finite"):
        save_model(tmp_path / "nan", cfg, bad)
    assert not (tmp_path / "nan").exists()


def test_load_errors(tmp_path, tiny):
    from ematch_jax.io.model_dir import load_model, save_model
    from ematch_jax.model import get_config

    cfg, params = tiny
    with pytest.raises(CheckpointError, match="no such model directory"):
        load_model(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match="no config.json"):
        load_model(tmp_path / "empty")

    d = save_model(tmp_path / "m", cfg, params)
    cfg_text = (d / "config.json").read_text()

    # a config that does not fit the stored parameters
    doc = json.loads(cfg_text)
    doc["config"] = get_config("tiny", feature_channels=48).to_dict()
    (d / "config.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="do not match its config.*mis-shaped"):
        load_model(d)
    doc["config"] = get_config("tiny", tasks=("flow",)).to_dict()
    (d / "config.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="unexpected.*refine_disparity"):
        load_model(d)

    (d / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="corrupt JSON"):
        load_model(d)
    doc = json.loads(cfg_text)
    doc["config"]["bins"] = "many"
    (d / "config.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError):
        load_model(d)

    (d / "config.json").write_text(cfg_text)
    for f in (d / "params").rglob("*"):
        if f.is_file() and "manifest" in f.name:
            f.write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="cannot restore parameters"):
        load_model(d)
