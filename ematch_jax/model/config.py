"""EMatch configuration: one frozen, JSON-able dataclass and the named presets.

``get_config('paper')`` is the released network (9,215,368 parameters with both heads);
``get_config('tiny')`` keeps the same structure at CPU-test size.
"""
from __future__ import annotations

import dataclasses
import json
import numbers
from typing import Any

from ematch_jax.errors import SettingsError
from ematch_jax.tasks import TASKS

DTYPES = ("float32", "bfloat16", "float16", "float64")
COMPAT = ("official", "corrected")

DEFAULT_MATCHERS = (("flow", ("global_2d", "local_2d")), ("disparity", ("global_1d", "local_1d")))


def _as_matchers(value) -> tuple:
    """Normalise ``{'flow': (a, b), ...}`` or a tuple of pairs into a sorted-by-TASKS tuple of pairs."""
    items = dict(value.items() if isinstance(value, dict) else value)
    return tuple((task, tuple(items[task])) for task in TASKS if task in items) + tuple(
        (k, tuple(v)) for k, v in items.items() if k not in TASKS)


def _record_matcher_modules(matchers: tuple, given: dict) -> tuple:
    """Sorted ``(name, module)`` pairs of the non-built-in matchers named in ``matchers``: the module
    from ``given`` (a saved config's record) or else from ``register_matcher``'s record."""
    try:
        from ematch_jax.model.matching import BUILTIN_MATCHERS, MATCHER_MODULES
    except ImportError:  # pragma: no cover
        return tuple(sorted(given.items()))
    used = {name for _, names in matchers for name in names} - BUILTIN_MATCHERS
    modules = {**MATCHER_MODULES, **given}
    return tuple(sorted((name, modules[name]) for name in used if name in modules))


@dataclasses.dataclass(frozen=True)
class EMatchConfig:
    """Every size and switch of the network. Field groups:

    - input: ``bins`` voxel bins, cut into ``groups`` temporal groups (the TRN runs once per group).
    - TRN: ``trn_dims`` hidden widths of the four ConvGRUs (1/2, 1/2, 1/4, 1/8), ``fpn_channels``,
      ``feature_channels`` (C, output of the encoder and width of the attention).
    - scales: ``multi_scale`` (1/8 then 1/4; False = 1/8 only, then convex x8 upsampling),
      ``upsample_factor`` (of the finest scale, 4), ``attn_splits`` per scale, ``matchers``
      per task and scale (names of ``ematch_jax.model.matching``), ``match_radius`` per scale;
      ``matcher_modules``: ``{name: module}`` of the non-built-in matchers used, filled in from
      ``register_matcher``'s records, so that a process loading the config can import the module that
      registers them (omitted from ``to_dict`` when empty).
    - SCA: ``num_blocks`` (self layer + cross-with-FFN layer each), ``num_heads`` (only 1),
      ``ffn_expansion``.
    - refinement: ``num_refine`` iterations per scale, ``corr_radius`` of the 81-channel lookup,
      ``hidden_dim`` / ``context_dim`` (ConvGRU state and context), ``motion_channels``
      ``(convc1, convc2, convf1, convf2, out)``, ``upsampler_channels``.
    - ``tasks``: heads present; ``compat``: ``'official'`` reproduces the release with its quirks,
      ``'corrected'`` (default) looks disparity up at ``(x - d, y)`` and only the residual at scale 1,
      and clamps disparity at 0 with a straight-through gradient (``model.ematch.clamp_disparity``).
    - ablations (paper Table 4): ``use_trn`` (False: plain CNN on the stacked bins), ``use_convgru``
      (False: the groups pass the same conv stack independently, no recurrence/FPN, and the 1/8 and
      1/4 features are summed over groups), ``use_sca``, ``use_self_attn``, ``use_cross_attn``
      (False: the second layer of a block attends to its own view), ``use_ffn``, ``use_position``,
      ``use_refinement`` (False: matching only).
    - ``dtype``: compute dtype (params stay float32; ``float64`` needs ``jax.enable_x64``);
      ``remat``: rematerialise the TRN steps and the attention blocks in the backward pass;
      ``scan_unroll``: unroll the TRN's scan over the groups (the same numbers; XLA:CPU compiles
      convolutions inside a loop body without its fast kernels, far slower in training; False keeps
      one loop body: faster compilation, smaller programs);
      ``precision``: ``None`` (the backend's default, TF32 on recent NVIDIA GPUs) or
      ``'highest'`` / ``'high'`` / ``'default'`` for every conv and matmul of the forward (use
      ``'highest'`` to reproduce the release's float32 numbers on a GPU);
      ``position_trig``: how the float32 sine-position tables are rounded, ``'auto'`` (MKL's vector
      math where it loads, as PyTorch on CPU: bit for bit the release's tables; else correctly
      rounded), ``'mkl'`` or ``'numpy'`` (``ematch_jax.model.position``; one ulp apart in ~4% of the entries).
    """

    bins: int = 15
    groups: int = 5
    trn_dims: tuple = (24, 32, 48, 64)
    fpn_channels: int = 64
    feature_channels: int = 128
    multi_scale: bool = True
    upsample_factor: int = 4
    attn_splits: tuple = (1, 8)
    matchers: Any = DEFAULT_MATCHERS
    matcher_modules: Any = ()
    match_radius: tuple = (0, 4)
    num_blocks: int = 6
    num_heads: int = 1
    ffn_expansion: int = 4
    num_refine: int = 3
    corr_radius: int = 4
    hidden_dim: int = 128
    context_dim: int = 128
    motion_channels: tuple = (256, 192, 128, 64, 128)
    upsampler_channels: int = 256
    tasks: tuple = ("flow", "disparity")
    compat: str = "corrected"
    use_trn: bool = True
    use_convgru: bool = True
    use_sca: bool = True
    use_self_attn: bool = True
    use_cross_attn: bool = True
    use_ffn: bool = True
    use_position: bool = True
    use_refinement: bool = True
    dtype: str = "float32"
    remat: bool = False
    scan_unroll: bool = True
    precision: str | None = None
    position_trig: str = "auto"

    def __post_init__(self):
        for name in ("trn_dims", "attn_splits", "match_radius", "motion_channels", "tasks"):
            value = getattr(self, name)
            if isinstance(value, str) or not hasattr(value, "__iter__"):
                raise ValueError(f"EMatchConfig.{name} must be a sequence, got {value!r}")
            object.__setattr__(self, name, tuple(value))
        object.__setattr__(self, "matchers", _as_matchers(self.matchers))
        given = self.matcher_modules
        given = dict(given.items() if isinstance(given, dict) else (given or ()))
        object.__setattr__(self, "matcher_modules", tuple(sorted(given.items())))
        self.validate()
        object.__setattr__(self, "matcher_modules", _record_matcher_modules(self.matchers, given))

    # ------------------------------------------------------------------ derived
    @property
    def num_scales(self) -> int:
        return 2 if self.multi_scale else 1

    @property
    def group_bins(self) -> int:
        """Input channels of one TRN step."""
        return self.bins // self.groups if self.use_trn else self.bins

    @property
    def final_factor(self) -> int:
        """Upsampling factor of the last scale (4 with two scales, 8 with one)."""
        return self.upsample_factor * (2 if not self.multi_scale else 1)

    def scale_factor(self, scale: int) -> int:
        """Upsampling factor from scale ``scale`` to full resolution (8 at 1/8, 4 at 1/4)."""
        return self.final_factor * 2 ** (self.num_scales - 1 - scale)

    @property
    def num_predictions(self) -> int:
        """N: predictions returned in training mode."""
        return self.num_scales * (1 + (self.num_refine if self.use_refinement else 0))

    @property
    def stride(self) -> int:
        """H and W must be multiples of this (32 for the paper config)."""
        import math

        s = 32
        for scale in range(self.num_scales):
            s = math.lcm(s, (8 // 2 ** scale) * self.attn_splits[scale])
        return s

    def matcher_names(self, task: str) -> tuple:
        return dict(self.matchers)[task]

    # --------------------------------------------------------------- validation
    @classmethod
    def parse_field(cls, name: str, text: str, *, key: str | None = None) -> Any:
        """The value of field ``name`` from a ``--set`` string, parsed strictly by the field's type:
        booleans ``true``/``false``/``1``/``0``/``yes``/``no``, integers (not ``2.5``), strings
        (``null`` where ``None`` is allowed), sequences as ``[a, b]``, ``a,b`` or ``axb``, ``matchers``
        as JSON. A value of the wrong type raises :class:`SettingsError` naming ``key`` (default
        ``name``); ranges are checked by :meth:`validate`."""
        key = key or name
        kind = {f.name: f.type for f in dataclasses.fields(cls)}[name]
        t = text.strip()
        low = t.lower()
        if kind == "bool":
            if low in ("true", "1", "yes", "false", "0", "no"):
                return low in ("true", "1", "yes")
            raise SettingsError(f"{key}={text!r}: expected true or false (also 1/0, yes/no)")
        if kind == "int":
            try:
                return int(t)
            except ValueError:
                raise SettingsError(f"{key}={text!r}: expected an integer") from None
        if kind.startswith("str"):
            if low in ("null", "none") and "None" in kind:
                return None
            return t
        if kind == "tuple":
            try:
                value = json.loads(t)
            except json.JSONDecodeError:
                sep = "," if "," in t else ("x" if all(p.strip().isdigit() for p in t.split("x")) else ",")
                value = [p.strip() for p in t.split(sep) if p.strip()]
            if not isinstance(value, list):
                value = [value]
            return tuple(int(v) if isinstance(v, str) and v.lstrip("-").isdigit() else v for v in value)
        try:
            return json.loads(t)
        except json.JSONDecodeError:
            raise SettingsError(f"{key}={text!r}: expected JSON (e.g. {{\"flow\": [\"global_2d\", \"local_2d\"]}})") from None

    def validate(self) -> None:
        def bad(msg):
            raise SettingsError(f"invalid EMatchConfig: {msg}")

        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.type == "bool" and type(v).__name__ not in ("bool", "bool_"):
                bad(f"{f.name}={v!r}: expected true or false")
            if f.type == "int" and (isinstance(v, bool) or not isinstance(v, numbers.Integral)):
                bad(f"{f.name}={v!r}: expected an integer")
            if f.type.startswith("str") and not (isinstance(v, str) or (v is None and "None" in f.type)):
                bad(f"{f.name}={v!r}: expected a string")
            if f.type == "tuple" and f.name != "tasks" and not all(
                    isinstance(x, numbers.Integral) and not isinstance(x, bool) for x in v):
                bad(f"{f.name}={list(v)!r}: expected a list of integers")
        if not self.tasks or any(t not in TASKS for t in self.tasks) or len(set(self.tasks)) != len(self.tasks):
            bad(f"tasks={list(self.tasks)!r}: expected a non-empty list of distinct tasks of: {', '.join(TASKS)}")
        if self.compat not in COMPAT:
            bad(f"compat={self.compat!r}: expected one of: {', '.join(COMPAT)}")
        if self.precision not in (None, "default", "high", "highest"):
            bad(f"precision={self.precision!r}: expected one of: default, high, highest, or null (the backend's default)")
        from ematch_jax.model.position import TRIG_MODES

        if self.position_trig not in TRIG_MODES:
            bad(f"position_trig={self.position_trig!r}: expected one of: {', '.join(TRIG_MODES)}")
        if self.dtype not in DTYPES:
            bad(f"dtype={self.dtype!r}: expected one of: {', '.join(DTYPES)}")
        if self.groups < 1:
            bad(f"groups={self.groups}: expected an integer >= 1")
        if self.bins < 1 or (self.use_trn and self.bins % self.groups):
            g = self.groups if self.use_trn else 1
            bad(f"bins={self.bins}: expected a positive multiple of groups={g} (divisible by groups: {g}, {2 * g}, "
                f"{3 * g}, ...)")
        if len(self.trn_dims) != 4 or min(self.trn_dims) < 1:
            bad(f"trn_dims={list(self.trn_dims)}: expected 4 integers >= 1 (the widths of the four ConvGRUs)")
        if self.num_heads != 1:
            bad(f"num_heads={self.num_heads}: expected 1 (the only one implemented, as in the release)")
        n = self.num_scales
        if len(self.attn_splits) < n or len(self.match_radius) < n:
            bad(f"attn_splits={list(self.attn_splits)}, match_radius={list(self.match_radius)}: expected {n} entries each "
                "(one per scale)")
        if min(self.attn_splits[:n]) < 1:
            bad(f"attn_splits={list(self.attn_splits)}: expected integers >= 1")
        from ematch_jax.model import _matcher_registry

        recorded = dict(self.matcher_modules)
        if not all(isinstance(k, str) and isinstance(v, str) and v for k, v in recorded.items()):
            bad(f"matcher_modules must map matcher names to module names, got {recorded}")
        known = _matcher_registry()
        for task in self.tasks:
            names = dict(self.matchers).get(task)
            if names is None or len(names) < n:
                bad(f"matchers[{task!r}] needs {n} names, got {names}")
            if known is not None:
                for name in names[:n]:
                    if name not in known and name in recorded:
                        from ematch_jax.model.matching import import_matcher_module

                        import_matcher_module(name, recorded[name])  # MatcherImportError (a ValueError)
                        known = _matcher_registry()
                    if name not in known:
                        bad(f"unknown matcher {name!r} for {task} (known: {sorted(known)}; "
                            "a fork's matcher needs ematch_jax.model.matching.register_matcher)")
        if len(self.motion_channels) != 5 or min(self.motion_channels) < 1:
            bad(f"motion_channels={list(self.motion_channels)}: expected 5 integers >= 1 (convc1, convc2, convf1, convf2, out)")
        if self.motion_channels[4] <= 2:
            bad(f"motion_channels={list(self.motion_channels)}: expected the last (out) > 2, the displacement channels")
        for name in ("feature_channels", "hidden_dim", "context_dim", "fpn_channels",
                     "upsampler_channels", "upsample_factor", "ffn_expansion"):
            if getattr(self, name) < 1:
                bad(f"{name}={getattr(self, name)}: expected an integer >= 1")
        for name, lo in (("num_blocks", 0), ("num_refine", 0), ("corr_radius", 1)):
            if getattr(self, name) < lo:
                bad(f"{name}={getattr(self, name)}: expected an integer >= {lo}")
        if min(self.match_radius[:n]) < 0:
            bad(f"match_radius={list(self.match_radius)}: expected integers >= 0")

    # ----------------------------------------------------------- serialisation
    def to_dict(self) -> dict:
        """JSON-able dict (tuples as lists, matchers as a dict)."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "matchers":
                v = {k: list(names) for k, names in v}
            elif f.name == "matcher_modules":
                if not v:
                    continue  # configs without fork matchers stay as they were
                v = dict(v)
            elif isinstance(v, tuple):
                v = list(v)
            out[f.name] = v
        return out

    @classmethod
    def from_dict(cls, d: dict) -> "EMatchConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown EMatchConfig fields: {unknown}")
        return cls(**d)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    def replace(self, **overrides) -> "EMatchConfig":
        return dataclasses.replace(self, **overrides)


PRESETS = {
    "paper": {},
    "tiny": dict(
        trn_dims=(8, 8, 16, 16),
        fpn_channels=8,
        feature_channels=32,
        num_blocks=2,
        num_refine=1,
        hidden_dim=32,
        context_dim=32,
        motion_channels=(32, 24, 16, 16, 32),
        upsampler_channels=32,
        attn_splits=(1, 2),
    ),
}


def get_config(name: str = "paper", **overrides) -> EMatchConfig:
    """Preset ``'paper'`` (the released sizes) or ``'tiny'`` (CPU tests), with field overrides."""
    if name not in PRESETS:
        raise ValueError(f"unknown EMatch preset {name!r} (known: {sorted(PRESETS)})")
    return EMatchConfig(**{**PRESETS[name], **overrides})
