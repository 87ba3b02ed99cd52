"""Training recipes: one dataclass of every training setting, the named presets, ``--set`` overrides.

Presets (:data:`RECIPES`, :func:`get_recipe`):

- ``paper-stage1``: the release's first stage: 400k steps, crop 288x384, batch 4, peak lr 3e-4,
  ``pct_start`` 0.01, OneCycle over ``steps + 10000`` (``+ 20000`` unified), the paper model with
  ``model.remat=auto`` (both stages: rematerialisation chosen from the crop and batch).
- ``paper-stage2``: 150k steps, crop 480x640, batch 1, lr 1e-5, ``pct_start`` 0 (no warm-up);
  start it from stage 1 with ``--init-from`` (a model directory, e.g. ``WORKDIR/export/last``).
- ``tiny``: the tiny model on small crops; learns visibly within minutes on a 2-core CPU on
  synthetic data (OneCycle over exactly ``steps``).
- ``synthetic-cpu``: the tiny model, trained within two hours on a 2-core CPU on DSEC-like
  synthetic data (``ematch-jax synth``'s defaults at 240x320); full-width crops, so the stereo head's
  global 1-D matcher sees the whole rows it is evaluated on. ``experiments/train_builtin.py`` runs it
  end to end; its result is the package's ``builtin:synthetic-tiny``.

``--set key=value`` overrides any field (:func:`apply_overrides`); ``model.<field>=value`` goes to the
model config (``EMatchConfig`` fields, e.g. ``model.use_sca=false``, ``model.remat=false``,
``model.dtype=bfloat16``). Values are parsed by the field's type, strictly: booleans take only
``true``/``false``, ``1``/``0``, ``yes``/``no`` (any case); integers reject ``2.5``; numbers reject ``abc``;
``null`` only where the field may be empty; ``crop=96x128``, ``crop=96,128`` and ``crop=[96,128]`` work.
:meth:`TrainConfig.validate` then checks every field against its type and range (:data:`FIELD_RULES`);
a bad value is a one-line :class:`~ematch_jax.errors.SettingsError` naming the key, the value and what
is allowed, raised before anything is written to a workdir.
"""
from __future__ import annotations

import dataclasses
import json
from typing import Any

from ematch_jax.errors import SettingsError
from ematch_jax.settings import (Bool, Check, Choice, Fields, Int, Ints, Number, Rule, Str, fail, from_dict, parse,
                                 rules, setting, unknown, validate)
from ematch_jax.settings import check_options  # noqa: F401 - the commands check their options with it

MODES = ("flow", "disparity", "unified")
OPS_CHOICES = ("auto", "cpu", "xla")
#: the model's spatial stride: every crop side must be a multiple of it (a model config may ask for more,
#: ``EMatchConfig.stride``, checked by :meth:`TrainConfig.model_config`)
CROP_MULTIPLE = 32
SEED_MAX = 2**31 - 1

#: fields that may differ between the run in a workdir and a resumed run (everything else must match); ``ops``
#: picks only between the built-in XLA and CPU forms: a fork's functions are compared through the workdir's
#: swap-point record (:mod:`ematch_jax.model.swap_points`)
RESUME_SAFE_FIELDS = frozenset(
    {"workdir", "data", "cache_dir", "log_every", "val_every", "val_max_samples", "keep_last", "ckpt_every",
     "prefetch", "progress", "multihost", "num_devices", "export", "tensorboard", "compile_cache",
     "ckpt_async", "ops", "coordinator_timeout", "val_images"}
)


def _model_presets():
    from ematch_jax.model.config import PRESETS

    return sorted(PRESETS)


def _loss_names():
    from ematch_jax.train.losses import LOSSES

    return sorted(LOSSES)


def _sharding_rules():
    from ematch_jax.train.sharding import PARAM_RULES

    return list(PARAM_RULES)


def _model_config_class():
    from ematch_jax.model.config import EMatchConfig

    return EMatchConfig


_LOSS = dict(builtin=("l1", "smooth_l1", "l2", "epe"), extra_ok=lambda v: ":" in v or v == "default",
             extra="register_loss adds names; 'module:function' records a loss function passed to train()")
_CROP = Ints(CROP_MULTIPLE, length=2, multiple=CROP_MULTIPLE, sep="x", optional=True,
             text=f"HxW, two multiples of {CROP_MULTIPLE} (e.g. 96x128; [96, 128] and 96,128 work too), "
                  "or null (the full frames)")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Every training setting. Groups:

    - what: ``mode`` (``flow`` | ``disparity`` | ``unified``), ``data`` (DSEC-format root),
      ``workdir``, ``recipe`` (name it came from), ``init_from`` (model directory for cross-task /
      stage-2 initialisation).
    - model: ``model_preset`` (``paper`` | ``tiny``) and ``model`` (field overrides of ``EMatchConfig``;
      ``tasks`` defaults to the mode's tasks).
    - data: ``batch_size`` (global), ``crop`` (H, W), ``augment``, ``bins``, ``cache_dir`` (voxel cache),
      ``prefetch``, ``seed`` (data order, augmentation, initialisation); MVSEC folders: ``mvsec_split`` (the
      protocol), ``mvsec_sequence`` / ``mvsec_frames`` (``"A:B"``: train on that recording / those samples).
    - optimisation: ``steps``, ``lr`` (peak), ``pct_start``, ``div_factor``, ``final_div_factor``,
      ``schedule_extra`` (OneCycle length = ``steps + schedule_extra``; ``None`` = the release's
      10000 single-task / 20000 unified), ``weight_decay``, ``grad_clip``.
    - loss: ``gamma``, ``max_value``, ``loss_flow`` / ``loss_disparity`` (names of ``ematch_jax.train.losses.LOSSES``,
      ``register_loss`` adds some; a function passed as ``train(..., losses={task: fn})`` is recorded as
      ``'module:qualname'``).
    - bookkeeping: ``log_every``, ``ckpt_every``, ``keep_last``, ``ckpt_async`` (Orbax writes in the
      background while training goes on; False: every save completes before the next step, for
      runs that get paused, e.g. SIGSTOPped, longer than Orbax's 300 s wait), ``val_every``
      (0 = never), ``val_max_samples``, ``val_images`` (validation samples drawn into TensorBoard at every
      validation, the same ones each time; 0 = none), ``progress`` (tqdm bar), ``tensorboard``.
    - devices: ``num_devices`` (None = all), ``sharding`` (rule of ``train.sharding.PARAM_RULES``),
      ``multihost``, ``coordinator_timeout`` (seconds a multi-process run's process may take to join the
      cluster before it exits with a one-line message), ``compile_cache`` (persistent XLA cache folder;
      ``""`` disables, ``None`` = default).
    """

    mode: str = setting("flow", Choice(MODES))
    data: str = setting("", Str())
    workdir: str = setting("", Str())
    recipe: str = setting("custom", Str())
    init_from: str | None = setting(None, Str(optional=True))
    model_preset: str = setting("paper", Choice(_model_presets, builtin=("paper", "tiny")))
    model: dict = setting(default_factory=dict, rule=Fields(
        _model_config_class, text="a dict of EMatchConfig fields (--set model.<field>=value)"))
    batch_size: int = setting(4, Int(1))
    crop: tuple = setting((288, 384), _CROP)
    augment: bool = setting(True, Bool())
    bins: int = setting(15, Int(1))
    cache_dir: str | None = setting(None, Str(optional=True))
    prefetch: int = setting(2, Int(0, note="batches loaded ahead; 0 = none"))
    seed: int = setting(0, Int(0, SEED_MAX))
    steps: int = setting(400_000, Int(1))
    lr: float = setting(3e-4, Number(0, lo_open=True))
    pct_start: float = setting(0.01, Number(0, 1, hi_open=True))
    div_factor: float = setting(25.0, Number(0, lo_open=True))
    final_div_factor: float = setting(1e4, Number(0, lo_open=True))
    schedule_extra: int | None = setting(None, Int(0, optional=True, note="null = 10000, 20000 unified"))
    weight_decay: float = setting(0.01, Number(0))
    grad_clip: float = setting(1.0, Number(0, note="0 = no clipping"))
    gamma: float = setting(0.8, Number(0, 1, lo_open=True))
    max_value: float = setting(400.0, Number(0, lo_open=True))
    loss_flow: str = setting("l1", Choice(_loss_names, **_LOSS))
    loss_disparity: str = setting("smooth_l1", Choice(_loss_names, **_LOSS))
    log_every: int = setting(100, Int(1))
    ckpt_every: int = setting(1000, Int(1))
    keep_last: int = setting(3, Int(1))
    ckpt_async: bool = setting(True, Bool())
    val_every: int = setting(10_000, Int(0, note="0 = never"))
    val_max_samples: int | None = setting(200, Int(1, optional=True, note="null = all"))
    val_images: int = setting(4, Int(0, note="validation panels in TensorBoard; 0 = none"))
    progress: bool = setting(True, Bool())
    tensorboard: bool = setting(True, Bool())
    num_devices: int | None = setting(None, Int(1, optional=True, note="null = all"))
    sharding: str = setting("replicated", Choice(_sharding_rules, builtin=("replicated", "fsdp")))
    multihost: bool = setting(False, Bool())
    coordinator_timeout: int = setting(300, Int(1, note="seconds to join a multi-process cluster"))
    compile_cache: str | None = setting(None, Str(optional=True, note="'' = off, null = the default folder"))
    ops: str = setting("auto", Choice(OPS_CHOICES))
    mvsec_split: str | None = setting(None, Str(optional=True, note="MVSEC data: dt1, dt4 (flow), split1, split3 (disparity)"))
    mvsec_sequence: str | None = setting(None, Str(optional=True, note="MVSEC data: train on this recording instead of the split's"))
    mvsec_frames: str | None = setting(None, Str(optional=True, note="MVSEC data: training samples A:B (image / depth frame numbers)"))

    __settings_checks__ = (
        Check("batch_size", lambda c: c.num_devices is None or c.batch_size % c.num_devices == 0,
              lambda c: f"a multiple of num_devices={c.num_devices} (the global batch is split evenly over the devices)"),
    )
    __settings_name__ = "training setting"

    def __post_init__(self):
        if not self.crop and isinstance(self.crop, (tuple, list)):
            object.__setattr__(self, "crop", None)  # () / []: the full frames, as before
        if self.model is None:
            object.__setattr__(self, "model", {})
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
        cfg = get_config(self.model_preset, **overrides)
        if cfg.bins != self.bins:
            key, value = ("model.bins", cfg.bins) if "bins" in self.model else ("bins", self.bins)
            raise fail(key, value, f"the data's voxel bins (bins={self.bins}) equal to the model's input bins "
                       f"(model.bins={cfg.bins}): set both, e.g. --set bins={value} --set model.bins={value} "
                       f"(model.bins must be a multiple of model.groups={cfg.groups})")
        if self.crop is not None and any(c % cfg.stride for c in self.crop):
            raise fail("crop", _CROP.show(self.crop), f"HxW, two multiples of {cfg.stride} "
                       "(this model's stride, EMatchConfig.stride)")
        return cfg

    def validate(self) -> None:
        """Check every field by its rule (:mod:`ematch_jax.settings`; ints and crops are normalised, e.g.
        ``lr=1`` -> ``1.0``, ``crop=[96, 128]`` -> ``(96, 128)``; ``model``'s entries by ``EMatchConfig``'s
        rules); a bad one raises a one-line :class:`~ematch_jax.errors.SettingsError` (a ``ValueError``)
        naming the key, the value and what is allowed. Runs on construction and on every ``replace``."""
        validate(self)

    # ----------------------------------------------------------- serialisation
    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["crop"] = list(self.crop) if self.crop else None
        model = {k: dict(v) if k == "matchers" else v for k, v in self.model.items()}  # matchers as a dict
        d["model"] = json.loads(json.dumps(model))  # nested tuples as lists, as saved
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        return from_dict(cls, d)

    def replace(self, **kw) -> "TrainConfig":
        return dataclasses.replace(self, **kw)


#: the rule of every :class:`TrainConfig` field (what ``validate`` checks and ``--set`` parses)
FIELD_RULES: dict[str, Rule] = rules(TrainConfig)

RECIPES: dict[str, dict[str, Any]] = {
    "paper-stage1": dict(model_preset="paper", steps=400_000, crop=(288, 384), batch_size=4, lr=3e-4, pct_start=0.01,
                         schedule_extra=None, log_every=100, ckpt_every=1000, val_every=10_000, model={"remat": "auto"}),
    "paper-stage2": dict(model_preset="paper", steps=150_000, crop=(480, 640), batch_size=1, lr=1e-5, pct_start=0.0,
                         schedule_extra=None, log_every=100, ckpt_every=1000, val_every=10_000, model={"remat": "auto"}),
    "tiny": dict(model_preset="tiny", steps=300, crop=(96, 128), batch_size=4, lr=4e-4, pct_start=0.05,
                 schedule_extra=0, log_every=10, ckpt_every=50, keep_last=2, val_every=100, val_max_samples=32),
    # the release's MVSEC runs (scripts/train/{flow,disparity}/mvsec_ematch_*.sh, train_mvsec_ematch_*.py): flow
    # batch 8, 300k steps, 256x256 crops; disparity (see MVSEC_DISPARITY) batch 4, 200k steps, 256x320; AdamW
    # lr 1e-4, OneCycle over steps + 10000. Their MVSEC augmentation has the DSEC one's constants and sparse resize
    # (ematch_jax.data.augment, which the loader applies to MVSEC samples too)
    "mvsec": dict(model_preset="paper", steps=300_000, crop=(256, 256), batch_size=8, lr=1e-4, pct_start=0.01,
                  grad_clip=1.0, schedule_extra=None, log_every=100, ckpt_every=1000, val_every=10_000),
    "synthetic-cpu": dict(model_preset="tiny", steps=1800, crop=(128, 320), batch_size=2, lr=8e-4, pct_start=0.05,
                          schedule_extra=0, log_every=20, ckpt_every=100, keep_last=2, val_every=400,
                          val_max_samples=32),
}


#: what the ``mvsec`` recipe changes for ``mode="disparity"`` (the release's disparity script) and ``"unified"``
#: (scripts/train/unified/mvsec_ematch.sh: batch 6, 200k steps; crops of its configs, 256x320 for split1/3)
MVSEC_DISPARITY = dict(steps=200_000, crop=(256, 320), batch_size=4)
MVSEC_UNIFIED = dict(steps=200_000, crop=(256, 256), batch_size=6, schedule_extra=10_000)  # its OneCycle: +10k


BUILTIN_RECIPES = frozenset(RECIPES)


def register_recipe(name: str, settings: dict, *, overwrite: bool = False) -> dict:
    """Make ``settings`` (``TrainConfig`` fields, as the entries of :data:`RECIPES`) a recipe by name
    (``get_recipe(name)``, ``train(get_recipe(name, ...))``); returns them.
    The registry rules of :func:`ematch_jax.registry.register` (built-in recipes are never replaced)."""
    from ematch_jax.registry import register

    if not isinstance(settings, dict):
        raise TypeError(f"register_recipe: {name!r}: settings must be a dict of TrainConfig fields, got "
                        f"{type(settings).__name__}")
    TrainConfig(**{**settings, "recipe": name})  # the settings' own errors now, not at first use
    return register(RECIPES, BUILTIN_RECIPES, "recipe", name, dict(settings), overwrite=overwrite,
                    callable_value=False, same=lambda old, new: old == new)


def get_recipe(name: str, **overrides) -> TrainConfig:
    """``TrainConfig`` of a named recipe with field overrides."""
    from ematch_jax.registry import lookup

    base = dict(lookup(RECIPES, "recipe", name))
    if name == "mvsec" and overrides.get("mode") == "disparity":
        base.update(MVSEC_DISPARITY)
    elif name == "mvsec" and overrides.get("mode") == "unified":
        base.update(MVSEC_UNIFIED)
        if str(overrides.get("mvsec_split", "")).startswith("split"):
            base["crop"] = (256, 320)
    return from_dict(TrainConfig, {**base, "recipe": name, **overrides})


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

    Values are parsed by the field's rule (:data:`FIELD_RULES`; ``model.<field>`` by ``EMatchConfig``'s), by
    :func:`ematch_jax.settings.parse`. Unknown keys and bad values raise :class:`SettingsError` (a
    ``ValueError``) naming the key and what is allowed.
    """
    if not items:
        return cfg
    kw: dict[str, Any] = {}
    model = dict(cfg.model)
    for item in items:
        if "=" not in item:
            raise SettingsError(f"--set {item!r}: expected key=value")
        key, text = item.split("=", 1)
        key = key.strip()
        if key.startswith("model."):
            model[key[len("model."):]] = parse(_model_config_class(), key[len("model."):], text)
        elif key.replace("-", "_") == "model":
            raise unknown(TrainConfig, key)
        else:
            kw[key.replace("-", "_")] = parse(TrainConfig, key.replace("-", "_"), text)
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


# ------------------------------------------------------------------------------ command-line options
#: the largest synthetic sensor side (the largest event cameras are 1280x720 / 1280x960; 100000x100000 would
#: need ~121 GiB)
SYNTH_MAX_SIDE = 4096

#: ``ematch-jax synth``'s numeric options (argparse ``dest`` -> rule), checked like ``--set`` values
SYNTH_OPTION_RULES: dict[str, Rule] = {
    "sequences": Int(1, 10_000),
    "test_sequences": Int(0, 10_000),
    "val_sequences": Int(0, 10_000, optional=True),
    "seed": Int(0, SEED_MAX),
    "height": Int(32, SYNTH_MAX_SIDE),
    "width": Int(32, SYNTH_MAX_SIDE),
    "duration_s": Number(0.3, 4000, note="one 100 ms flow pair at least; DSEC's uint32 microseconds at most"),
    "noise_rate": Number(0, 1000, optional=True, note="events per pixel per second"),
    "refractory_us": Number(0, 1_000_000, optional=True),
    "contrast": Number(0, 10, lo_open=True, optional=True, note="a log-intensity threshold"),
    "distortion": Number(-1, 1),
    "render_hz": Number(0, 1_000_000, lo_open=True, optional=True, note="frames per second"),
    "workers": Int(0, 1024, note="0 and 1: one process"),
}


#: the largest input side of a network run (DSEC's frames are 640x480; beyond this a run is an input mistake)
MAX_INPUT_SIDE = 8192

#: every command's numeric options (argparse ``dest`` -> rule): finite and in range, checked by the CLI before
#: anything runs (lower bounds a command checks itself, with its own message, are left to it)
COMMAND_OPTION_RULES: dict[str, dict[str, Rule]] = {
    "synth": SYNTH_OPTION_RULES,
    "demo": {"steps": Int(1), "sequences": Int(1, 10_000), "height": Int(32, SYNTH_MAX_SIDE),
             "width": Int(32, SYNTH_MAX_SIDE), "seed": Int(0, SEED_MAX),
             "duration_s": SYNTH_OPTION_RULES["duration_s"]},
    "export": {"height": Int(None, MAX_INPUT_SIDE), "width": Int(None, MAX_INPUT_SIDE), "batch": Int(None, 1024)},
    "predict": {"height": Int(None, MAX_INPUT_SIDE), "width": Int(None, MAX_INPUT_SIDE),
                "batch_size": Int(None, 4096)},
    "eval": {"constant": Number(0, 10_000, optional=True, note="px of disparity"), "batch_size": Int(None, 4096),
             "bins": Int(1, 256, optional=True), "pictures_per_sequence": Int(0, 100_000)},
    "check-submission": {"height": Int(1, MAX_INPUT_SIDE, optional=True),
                         "width": Int(1, MAX_INPUT_SIDE, optional=True), "max_listed": Int(0)},
    "cache-voxels": {"bins": Int(1, 256), "dt_ms": Int(1, 100_000, optional=True)},
    "show-voxels": {"index": Int(0), "bins": Int(1, 256)},
}
