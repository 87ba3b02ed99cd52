"""Mapping between the released PyTorch ``state_dict`` (``EventMatch``) and the NNX parameters.

Names: the NNX modules carry the release's module names, so a tensor name maps by a few renames
(``downsample.0 -> downsample.conv``, ``mlp.0/2 -> mlp.fc1/fc2``, ``upsampler.0/2 ->
upsampler.conv1/conv2``, ``refine_proj_{task} -> refine_proj_{task}.conv``) and the leaf
(``weight -> kernel``, or ``scale`` for LayerNorms). Layouts: conv ``OIHW -> HWIO``, linear
``[out, in] -> [in, out]``; float16 (and any float) -> float32.
"""
from __future__ import annotations

import re

import numpy as np

from ematch_jax.errors import CheckpointError

_RENAMES_TO_JAX = [
    (re.compile(r"\.downsample\.0\."), ".downsample.conv."),
    (re.compile(r"\.mlp\.0\."), ".mlp.fc1."),
    (re.compile(r"\.mlp\.2\."), ".mlp.fc2."),
    (re.compile(r"^upsampler\.0\."), "upsampler.conv1."),
    (re.compile(r"^upsampler\.2\."), "upsampler.conv2."),
    (re.compile(r"^(refine_proj_\w+?)\.(weight|bias)$"), r"\1.conv.\2"),
]
_RENAMES_TO_TORCH = [
    (re.compile(r"\.downsample\.conv\."), ".downsample.0."),
    (re.compile(r"\.mlp\.fc1\."), ".mlp.0."),
    (re.compile(r"\.mlp\.fc2\."), ".mlp.2."),
    (re.compile(r"^upsampler\.conv1\."), "upsampler.0."),
    (re.compile(r"^upsampler\.conv2\."), "upsampler.2."),
    (re.compile(r"^(refine_proj_\w+?)\.conv\.(weight|bias)$"), r"\1.\2"),
]


def jax_path_to_torch(path: tuple) -> str:
    """``('transformer', 'layers', 0, 'self_attn', 'norm1', 'scale')`` ->
    ``'transformer.layers.0.self_attn.norm1.weight'``."""
    *mods, leaf = (str(p) for p in path)
    leaf = {"kernel": "weight", "scale": "weight"}.get(leaf, leaf)
    name = ".".join(mods + [leaf])
    for pat, rep in _RENAMES_TO_TORCH:
        name = pat.sub(rep, name)
    return name


def _to_jax_layout(arr: np.ndarray, target_ndim: int) -> np.ndarray:
    if arr.ndim == 4:        # conv OIHW -> HWIO
        return np.transpose(arr, (2, 3, 1, 0))
    if arr.ndim == 2 and target_ndim == 2:  # linear [out, in] -> [in, out]
        return arr.T
    return arr


def _to_torch_layout(arr: np.ndarray) -> np.ndarray:
    if arr.ndim == 4:
        return np.transpose(arr, (3, 2, 0, 1))
    if arr.ndim == 2:
        return arr.T
    return arr


def _template(cfg):
    """Abstract ``(graphdef, flat param state)`` of ``EMatch(cfg)`` (no memory allocated)."""
    from flax import nnx

    from ematch_jax.model.ematch import EMatch

    model = nnx.eval_shape(lambda: EMatch(cfg, rngs=nnx.Rngs(0)))
    graphdef, state = nnx.split(model, nnx.Param)
    return graphdef, state


def expected_shapes(cfg) -> dict[str, tuple]:
    """``{torch name: PyTorch shape}`` of every tensor the release stores for ``cfg``."""
    _, state = _template(cfg)
    out = {}
    for path, var in nnx_flat(state):
        shape = tuple(var.shape)
        if len(shape) == 4:
            shape = (shape[3], shape[2], shape[0], shape[1])
        elif len(shape) == 2:
            shape = shape[::-1]
        out[jax_path_to_torch(path)] = shape
    return out


def nnx_flat(state):
    from flax import nnx

    return [(tuple(p), v) for p, v in nnx.to_flat_state(state)]


def _strip(state_dict: dict) -> dict:
    """Drop a ``module.`` (DataParallel) prefix and non-parameter buffers the release never has."""
    sd = dict(state_dict)
    if sd and all(isinstance(k, str) and k.startswith("module.") for k in sd):
        sd = {k[len("module."):]: v for k, v in sd.items()}
    return sd


def state_dict_to_params(state_dict: dict, cfg, *, source: str = "state dict"):
    """Released ``{name: array (PyTorch layout)}`` -> NNX ``Param`` state of ``EMatch(cfg)`` (float32).

    Raises :class:`CheckpointError` listing every missing, unexpected and mis-shaped tensor.
    Use with ``graphdef, _ = nnx.split(EMatch(cfg, rngs=...), nnx.Param)`` and ``nnx.merge``
    (or ``nnx.update(model, params)``).
    """
    import jax.numpy as jnp
    from flax import nnx

    sd = _strip(state_dict)
    _, state = _template(cfg)
    flat = nnx_flat(state)
    wanted = {jax_path_to_torch(p): (p, v) for p, v in flat}
    missing = sorted(set(wanted) - set(sd))
    extra = sorted(set(sd) - set(wanted))
    bad_shape, values = [], {}
    for name, (path, var) in wanted.items():
        if name not in sd:
            continue
        arr = np.asarray(sd[name])
        if not np.issubdtype(arr.dtype, np.floating) and arr.dtype.name != "bfloat16":
            bad_shape.append(f"{name}: dtype {arr.dtype} is not floating point")
            continue
        arr = _to_jax_layout(arr.astype(np.float32), len(var.shape))
        if tuple(arr.shape) != tuple(var.shape):
            bad_shape.append(f"{name}: expected {tuple(_to_torch_layout(np.empty(var.shape)).shape)}, "
                             f"got {tuple(np.asarray(sd[name]).shape)}")
            continue
        if not np.all(np.isfinite(arr)):
            bad_shape.append(f"{name}: holds NaN or infinite values")
            continue
        values[path] = arr
    if missing or extra or bad_shape:
        parts = []
        if missing:
            parts.append(f"missing {len(missing)} tensor(s): {', '.join(missing)}")
        if extra:
            parts.append(f"unexpected {len(extra)} tensor(s): {', '.join(extra)}")
        if bad_shape:
            parts.append(f"mis-shaped {len(bad_shape)} tensor(s): {'; '.join(bad_shape)}")
        err = CheckpointError(f"{source} does not match the EMatch configuration "
                              f"(tasks={list(cfg.tasks)}): " + " | ".join(parts))
        err.problems = len(missing) + len(extra) + len(bad_shape)
        raise err
    new_flat = [(p, v.replace(jnp.asarray(values[p]))) for p, v in flat]
    return nnx.from_flat_state(new_flat)


def params_to_state_dict(params, *, dtype=np.float32) -> dict[str, np.ndarray]:
    """Inverse of :func:`state_dict_to_params`: NNX params -> ``{torch name: array (PyTorch layout)}``."""
    out = {}
    for path, var in nnx_flat(params):
        arr = np.asarray(var[...] if hasattr(var, "__getitem__") else var)
        out[jax_path_to_torch(path)] = np.ascontiguousarray(_to_torch_layout(arr).astype(dtype))
    return out


def infer_config(state_dict: dict, **overrides):
    """The ``EMatchConfig`` (compat ``'official'``) of a released state dict, from its tensors:
    heads present -> ``tasks``; widths, block count and upsampling factor from the shapes.

    The number of temporal groups is not stored: ``bins = 5 * conv1 input channels`` (release).
    """
    from ematch_jax.model.config import get_config

    sd = _strip(state_dict)

    def shape(name):
        if name not in sd:
            raise CheckpointError(f"not an EMatch state dict: tensor {name!r} is missing")
        return tuple(np.shape(sd[name]))

    tasks = tuple(t for t in ("flow", "disparity") if f"refine_{t}.gru.convz.weight" in sd)
    has_refine = bool(tasks)
    if not tasks:
        raise CheckpointError("not an EMatch state dict: no refinement head (refine_flow / refine_disparity)")
    dims = tuple(shape(f"backbone.convGRU{i}.convz.weight")[0] for i in range(4))
    c = shape("backbone.conv2.weight")[0]
    blocks = sorted({int(m.group(1)) for k in sd for m in [re.match(r"transformer\.layers\.(\d+)\.", k)] if m})
    up = shape("upsampler.2.weight")[0]
    multi = "backbone.conv3.weight" in sd
    factor = int(round((up / 9) ** 0.5)) // (1 if multi else 2)
    head = f"refine_{tasks[0]}"
    kw = dict(
        tasks=tasks,
        compat="official",
        bins=5 * shape("backbone.conv1.weight")[1],
        groups=5,
        trn_dims=dims,
        fpn_channels=shape("fpn.latlayer0.weight")[0],
        feature_channels=c,
        num_blocks=len(blocks),
        multi_scale=multi,
        upsample_factor=factor,
        upsampler_channels=shape("upsampler.0.weight")[0],
        use_refinement=has_refine,
        hidden_dim=shape(f"{head}.gru.convz.weight")[0],
        context_dim=shape(f"refine_proj_{tasks[0]}.weight")[0] - shape(f"{head}.gru.convz.weight")[0],
        motion_channels=(shape(f"{head}.encoder.convc1.weight")[0], shape(f"{head}.encoder.convc2.weight")[0],
                         shape(f"{head}.encoder.convf1.weight")[0], shape(f"{head}.encoder.convf2.weight")[0],
                         shape(f"{head}.encoder.conv.weight")[0] + shape(f"{head}.encoder.convf1.weight")[1]),
        corr_radius=int(round(shape(f"{head}.encoder.convc1.weight")[1] ** 0.5)) // 2,
    )
    kw.update(overrides)
    return get_config("paper", **kw)


def release_config(tasks, compat: str = "official"):
    """The released network's configuration (the paper preset) with the given heads."""
    from ematch_jax.model.config import get_config

    return get_config("paper", compat=compat, tasks=tuple(tasks))


def differences_from_release(cfg) -> dict:
    """``{field: (cfg's value, the release's)}`` where ``cfg`` (e.g. inferred from a file) is not the released network."""
    release = release_config(cfg.tasks, cfg.compat).to_dict()
    return {k: (v, release.get(k)) for k, v in cfg.to_dict().items() if release.get(k) != v}


def params_from_release_file(state_dict: dict, cfg, *, source: str):
    """:func:`state_dict_to_params` against ``cfg``, the configuration inferred from the same file. A single
    mis-shaped tensor can make that inference wrong (then every tensor that depends on it looks mis-shaped,
    each "expected" shape read from the bad one): where the file also fails against the released network and
    fewer of its tensors disagree with that, the error lists those, with the released network's shapes."""
    try:
        return state_dict_to_params(state_dict, cfg, source=source)
    except CheckpointError as inferred_error:
        release = release_config(cfg.tasks, cfg.compat)
        if release == cfg:
            raise
        try:
            state_dict_to_params(state_dict, release, source=source)
        except CheckpointError as release_error:
            if getattr(release_error, "problems", 0) < getattr(inferred_error, "problems", 0):
                raise CheckpointError(f"{release_error} (shapes of the released network; the file's other tensors "
                                      "agree with it)") from None
        raise


def load_official(path, *, cfg=None, **overrides):
    """Read a released ``.pth`` without torch: ``(model, cfg)`` with the weights in place."""
    from flax import nnx

    from ematch_jax.model.ematch import EMatch
    from ematch_jax.io.torch_pth import load_state_dict

    sd = load_state_dict(path)
    if cfg is None:
        cfg = infer_config(sd, **overrides)
        params = params_from_release_file(sd, cfg, source=str(path))
    else:
        params = state_dict_to_params(sd, cfg, source=str(path))
    model = EMatch(cfg, rngs=nnx.Rngs(0))
    nnx.update(model, params)
    return model, cfg
