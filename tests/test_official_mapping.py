"""The released state_dict <-> NNX parameter mapping: names, layouts, dtypes and clear errors."""
from __future__ import annotations

import ast

import numpy as np
import pytest

from ematch_jax.errors import CheckpointError


def _tiny_model(**kw):
    from flax import nnx

    from ematch_jax.model import EMatch, get_config

    cfg = get_config("tiny", compat="official", **kw)
    return cfg, EMatch(cfg, rngs=nnx.Rngs(1))


def test_expected_names_and_shapes_match_the_release():
    from ematch_jax.model import get_config
    from ematch_jax.io.official import expected_shapes
    from conftest import official_fixture

    listed = {}
    for line in official_fixture("state_dict_keys.txt").read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        name, shape, _ = line.split("\t")
        listed[name] = tuple(ast.literal_eval(shape))
    assert len(listed) == 201
    assert expected_shapes(get_config("paper")) == listed


def test_roundtrip_tiny_and_layouts():
    from flax import nnx

    from ematch_jax.io.official import params_to_state_dict, state_dict_to_params

    cfg, model = _tiny_model()
    params = nnx.state(model, nnx.Param)
    sd = params_to_state_dict(params)
    # PyTorch layouts: conv OIHW, linear [out, in]
    k = np.asarray(model.backbone.conv1.kernel[...])
    np.testing.assert_array_equal(sd["backbone.conv1.weight"], np.transpose(k, (3, 2, 0, 1)))
    q = np.asarray(model.transformer.layers[0].self_attn.q_proj.kernel[...])
    np.testing.assert_array_equal(sd["transformer.layers.0.self_attn.q_proj.weight"], q.T)
    assert "transformer.layers.1.cross_attn_ffn.mlp.2.weight" in sd
    assert "backbone.resblock2.downsample.0.bias" in sd and "upsampler.2.weight" in sd
    assert "refine_proj_flow.weight" in sd and "transformer.layers.0.self_attn.norm1.weight" in sd
    # float16 in, float32 out, values preserved
    sd16 = {name: v.astype(np.float16) for name, v in sd.items()}
    back = state_dict_to_params(sd16, cfg)
    for (p, a), (_, b) in zip(nnx.to_flat_state(params), nnx.to_flat_state(back)):
        assert b[...].dtype == np.float32
        np.testing.assert_array_equal(np.asarray(b[...]), np.asarray(a[...]).astype(np.float16).astype(np.float32))
    # module. prefix of DataParallel checkpoints is accepted
    state_dict_to_params({"module." + k: v for k, v in sd.items()}, cfg)


def test_errors_name_missing_extra_and_misshaped():
    from flax import nnx

    from ematch_jax.io.official import params_to_state_dict, state_dict_to_params

    cfg, model = _tiny_model()
    sd = params_to_state_dict(nnx.state(model, nnx.Param))
    bad = dict(sd)
    del bad["fpn.smooth0.bias"]
    bad["extra.thing"] = np.zeros(3, np.float32)
    bad["upsampler.0.weight"] = np.zeros((1, 2, 3, 3), np.float32)
    with pytest.raises(CheckpointError) as info:
        state_dict_to_params(bad, cfg, source="ckpt.pth")
    msg = str(info.value)
    assert "ckpt.pth" in msg and "fpn.smooth0.bias" in msg and "extra.thing" in msg
    assert "upsampler.0.weight" in msg and "missing 1" in msg and "unexpected 1" in msg
    nan = dict(sd)
    nan["fpn.smooth0.bias"] = np.full_like(sd["fpn.smooth0.bias"], np.nan)
    with pytest.raises(CheckpointError, match="NaN"):
        state_dict_to_params(nan, cfg)


@pytest.mark.quick
def test_infer_config_single_task_and_tiny():
    from flax import nnx

    from ematch_jax.io.official import infer_config, params_to_state_dict

    cfg, model = _tiny_model(tasks=("disparity",))
    sd = params_to_state_dict(nnx.state(model, nnx.Param))
    inferred = infer_config(sd, attn_splits=cfg.attn_splits)
    assert inferred.tasks == ("disparity",)
    assert inferred.compat == "official"
    for field in ("trn_dims", "fpn_channels", "feature_channels", "num_blocks", "hidden_dim", "context_dim",
                  "motion_channels", "upsampler_channels", "upsample_factor", "corr_radius"):
        assert getattr(inferred, field) == getattr(cfg, field), field
    with pytest.raises(CheckpointError, match="refinement head"):
        infer_config({k: v for k, v in sd.items() if not k.startswith("refine")})


def test_release_checkpoint_loads(official_weights_path):
    from ematch_jax.io.official import load_official

    model, cfg = load_official(official_weights_path)
    assert cfg.tasks == ("flow", "disparity") and cfg.compat == "official"
    assert model.refine_disparity.flow_head.conv2.kernel[...].shape == (3, 3, 256, 1)
