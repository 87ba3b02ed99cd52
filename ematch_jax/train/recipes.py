"""Training recipes: one dataclass of every training setting, the named presets, ``--set`` overrides.

Presets (:data:`RECIPES`, :func:`get_recipe`):

- ``paper-stage1``: the release's first stage: 400k steps, crop 288x384, batch 4, peak lr 3e-4,
  ``pct_start`` 0.01, OneCycle over ``steps + 10000`` (``+ 20000`` unified), the paper model.
- ``paper-stage2``: 150k steps, crop 480x640, batch 1, lr 1e-5, ``pct_start`` 0 (no warm-up);
  start it from stage 1 with ``--init-from`` (a model directory, e.g. ``WORKDIR/export/last``).
- ``tiny``: the tiny model on small crops; learns visibly within minutes on a 2-core CPU on
  synthetic data (OneCycle over exactly ``steps``).

``--set key=value`` overrides any field (:func:`apply_overrides`); ``model.<field>=value`` goes to the
model config (``EMatchConfig`` fields, e.g. ``model.use_sca=false``, ``model.remat=true``,
``model.dtype=bfloat16``). Values are parsed as JSON when they parse (``true``, ``3e-4``, ``[96,128]``,
``null``), else taken as strings; ``crop=96x128`` and ``crop=96,128`` work too.
"""
from __future__ import annotations

import dataclasses
import json
from typing import Any

MODES = ("flow", "disparity", "unified")

#: fields that may differ between the run in a workdir and a resumed run (everything else must match)
RESUME_SAFE_FIELDS = frozenset(
    {"workdir", "data", "cache_dir", "log_every", "val_every", "val_max_samples", "keep_last", "ckpt_every",
     "prefetch", "progress", "multihost", "num_devices", "export", "tensorboard", "compile_cache",
     "ckpt_async", "ops"}
)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Every training setting. Groups:

    - what: ``mode`` (``flow`` | ``disparity`` | ``unified``), ``data`` (DSEC-format root),
      ``workdir``, ``recipe`` (name it came from), ``init_from`` (model directory for cross-task /
      stage-2 initialisation).
    - model: ``model_preset`` (``paper`` | ``tiny``) and ``model`` (field overrides of ``EMatchConfig``;
      ``tasks`` defaults to the mode's tasks).
    - data: ``batch_size`` (global), ``crop`` (H, W), ``augment``, ``bins``, ``cache_dir`` (voxel cache),
      ``prefetch``, ``seed`` (data order, augmentation, initialisation).
    - optimisation: ``steps``, ``lr`` (peak), ``pct_start``, ``div_factor``, ``final_div_factor``,
      ``schedule_extra`` (OneCycle length = ``steps + schedule_extra``; ``None`` = the release's
      10000 single-task / 20000 unified), ``weight_decay``, ``grad_clip``.
    - loss: ``gamma``, ``max_value``, ``loss_flow`` / ``loss_disparity`` (names of ``ematch_jax.train.losses.LOSSES``,
      ``register_loss`` adds some; a function passed as ``train(..., losses={task: fn})`` is recorded as
      ``'module:qualname'``).
    - bookkeeping: ``log_every``, ``ckpt_every``, ``keep_last``, ``ckpt_async`` (Orbax writes in the
      background while training goes on; False: every save completes before the next step, for
      runs that get paused, e.g. SIGSTOPped, longer than Orbax's 300 s wait), ``val_every``
      (0 = never), ``val_max_samples``, ``progress`` (tqdm bar), ``tensorboard``.
    - devices: ``num_devices`` (None = all), ``sharding`` (rule of ``train.sharding.PARAM_RULES``),
      ``multihost``, ``compile_cache`` (persistent XLA cache folder; ``""`` disables, ``None`` = default).
    """

    mode: str = "flow"
    data: str = ""
    workdir: str = ""
    recipe: str = "custom"
    init_from: str | None = None
    model_preset: str = "paper"
    model: dict = dataclasses.field(default_factory=dict)
    batch_size: int = 4
    crop: tuple = (288, 384)
    augment: bool = True
    bins: int = 15
    cache_dir: str | None = None
    prefetch: int = 2
    seed: int = 0
    steps: int = 400_000
    lr: float = 3e-4
    pct_start: float = 0.01
    div_factor: float = 25.0
    final_div_factor: float = 1e4
    schedule_extra: int | None = None
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    gamma: float = 0.8
    max_value: float = 400.0
    loss_flow: str = "l1"
    loss_disparity: str = "smooth_l1"
    log_every: int = 100
    ckpt_every: int = 1000
    keep_last: int = 3
    ckpt_async: bool = True
    val_every: int = 10_000
    val_max_samples: int | None = 200
    progress: bool = True
    tensorboard: bool = True
    num_devices: int | None = None
    sharding: str = "replicated"
    multihost: bool = False
    compile_cache: str | None = None
    ops: str = "auto"

    def __post_init__(self):
        object.__setattr__(self, "crop", tuple(int(c) for c in self.crop) if self.crop else None)
        object.__setattr__(self, "model", dict(self.model or {}))
        self.validate()

    # --------------------------------------------------------------- derived
    @property
    def tasks(self) -> tuple[str, ...]:
        """Tasks trained (the order of the updates in one step)."""
        return ("flow", "disparity") if self.mode == "unified" else (self.mode,)

    @property
    def schedule_total(self) -> int:
        extra = self.schedule_extra
        if extra is None:
            extra = 20_000 if self.mode == "unified" else 10_000
        return int(self.steps + extra)

    def model_config(self):
        """The resolved ``EMatchConfig`` (``tasks`` default: the trained tasks)."""
        from ematch_jax.model import get_config

        overrides = dict(self.model)
        overrides.setdefault("tasks", self.tasks)
        return get_config(self.model_preset, **overrides)

    def validate(self) -> None:
        def bad(msg):
            raise ValueError(f"invalid training config: {msg}")

        if self.mode not in MODES:
            bad(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.steps < 0 or self.batch_size < 1:
            bad("steps must be >= 0 and batch_size >= 1")
        if self.crop is not None and (len(self.crop) != 2 or min(self.crop) < 1):
            bad(f"crop must be (H, W), got {self.crop}")
        if self.ckpt_every < 1 or self.log_every < 1 or self.keep_last < 1:
            bad("ckpt_every, log_every and keep_last must be >= 1")
        if not 0.0 <= self.pct_start < 1.0:
            bad(f"pct_start must be in [0, 1), got {self.pct_start}")

    # ----------------------------------------------------------- serialisation
    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["crop"] = list(self.crop) if self.crop else None
        d["model"] = json.loads(json.dumps(self.model))  # nested tuples (e.g. matchers) as lists, as saved
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown training config fields: {unknown}")
        return cls(**d)

    def replace(self, **kw) -> "TrainConfig":
        return dataclasses.replace(self, **kw)


RECIPES: dict[str, dict[str, Any]] = {
    "paper-stage1": dict(model_preset="paper", steps=400_000, crop=(288, 384), batch_size=4, lr=3e-4, pct_start=0.01,
                         schedule_extra=None, log_every=100, ckpt_every=1000, val_every=10_000),
    "paper-stage2": dict(model_preset="paper", steps=150_000, crop=(480, 640), batch_size=1, lr=1e-5, pct_start=0.0,
                         schedule_extra=None, log_every=100, ckpt_every=1000, val_every=10_000),
    "tiny": dict(model_preset="tiny", steps=300, crop=(96, 128), batch_size=4, lr=4e-4, pct_start=0.05,
                 schedule_extra=0, log_every=10, ckpt_every=50, keep_last=2, val_every=100, val_max_samples=32),
}


def get_recipe(name: str, **overrides) -> TrainConfig:
    """``TrainConfig`` of a named recipe with field overrides."""
    if name not in RECIPES:
        raise ValueError(f"unknown recipe {name!r} (known: {sorted(RECIPES)})")
    return TrainConfig(**{**RECIPES[name], "recipe": name, **overrides})


def parse_value(text: str) -> Any:
    """JSON if it parses (``true``, ``1e-4``, ``[1, 2]``, ``null``); ``96x128`` -> [96, 128]; else the string."""
    low = text.strip()
    if low.lower() in ("true", "false", "none", "null"):
        return {"true": True, "false": False}.get(low.lower())
    try:
        return json.loads(low)
    except json.JSONDecodeError:
        pass
    for sep in ("x", ","):
        parts = low.split(sep)
        if len(parts) > 1 and all(p.strip().lstrip("-").isdigit() for p in parts):
            return [int(p) for p in parts]
    return text


def apply_overrides(cfg: TrainConfig, items: list[str] | None) -> TrainConfig:
    """Apply ``key=value`` strings (``--set``); ``model.<field>`` goes to the model overrides.

    Unknown keys raise ``ValueError`` naming the known ones.
    """
    if not items:
        return cfg
    fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    kw: dict[str, Any] = {}
    model = dict(cfg.model)
    for item in items:
        if "=" not in item:
            raise ValueError(f"--set {item!r}: expected key=value")
        key, text = item.split("=", 1)
        key = key.strip()
        value = parse_value(text)
        if key.startswith("model."):
            name = key[len("model."):]
            from ematch_jax.model import EMatchConfig

            known = {f.name for f in dataclasses.fields(EMatchConfig)}
            if name not in known:
                raise ValueError(f"--set {key}: EMatchConfig has no field {name!r} (fields: {', '.join(sorted(known))})")
            model[name] = value
            continue
        key = key.replace("-", "_")
        if key not in fields or key == "model":
            raise ValueError(f"--set {key}: unknown training setting (settings: {', '.join(sorted(fields))})")
        kw[key] = value
    return cfg.replace(model=model, **kw)


def incompatible_changes(saved: dict, new: dict) -> list[str]:
    """Fields (outside :data:`RESUME_SAFE_FIELDS`) whose values differ between two ``to_dict()``s."""
    out = []
    for k in sorted(set(saved) | set(new)):
        if k in RESUME_SAFE_FIELDS:
            continue
        if saved.get(k) != new.get(k):
            out.append(f"{k}: {saved.get(k)!r} -> {new.get(k)!r}")
    return out
