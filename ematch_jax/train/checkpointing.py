"""Training checkpoints with Orbax ``CheckpointManager`` in the workdir, and model-directory exports.

Layout of a workdir::

    config.json            the resolved TrainConfig and EMatchConfig of the run
    checkpoints/<step>/    the last ``keep_last`` full training states (params, optimiser state,
                           step, RNG) + a JSON of bookkeeping (best metric so far, ...)
    checkpoints_best/<step>/  the full training state of the best validation so far (one)
    export/last/, export/best/  model directories (``ematch_jax.io.model_dir.save_model``) for
                           ``eval``/``predict``/``--init-from``
    metrics.jsonl, events.out.tfevents.*   logs

Atomicity: Orbax writes a step into a temporary ``<step>.orbax-checkpoint-tmp-*`` folder and renames it
into place when complete, so a save killed midway leaves only a temporary folder, which
``latest_step`` ignores (and which is deleted when the manager opens); the last good checkpoint is
never touched. Exports are built under a temporary name and swapped in by ``save_model``.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import jax

from ematch_jax.errors import CheckpointError

CKPT_DIR = "checkpoints"
BEST_DIR = "checkpoints_best"
EXPORT_DIR = "export"


def _quiet_orbax():
    for name in ("absl", "orbax", "orbax.checkpoint"):
        logging.getLogger(name).setLevel(logging.ERROR)


class TrainCheckpoints:
    """The run's two Orbax managers (last K, best 1). ``save``/``restore_latest``/``close``."""

    def __init__(self, workdir, *, keep_last: int = 3, async_save: bool = True):
        import orbax.checkpoint as ocp

        _quiet_orbax()
        self.workdir = Path(workdir).absolute()

        def manager(sub, keep):
            opts = ocp.CheckpointManagerOptions(
                max_to_keep=keep,
                create=True,
                cleanup_tmp_directories=True,
                enable_async_checkpointing=async_save,
            )
            return ocp.CheckpointManager(self.workdir / sub, options=opts, item_names=("state", "meta"))

        self._last = manager(CKPT_DIR, keep_last)
        self._best = manager(BEST_DIR, 1)

    # ------------------------------------------------------------------ save
    def save(self, step: int, state, meta: dict, *, best: bool = False) -> None:
        """Save ``state`` (a TrainState) at ``step`` with the JSON ``meta``; also as best when ``best``."""
        import orbax.checkpoint as ocp

        def args():
            return ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta))

        if step not in self._last.all_steps():
            self._last.save(step, args=args(), force=True)
        if best:
            self._best.save(step, args=args(), force=True)

    # --------------------------------------------------------------- restore
    def latest_step(self) -> int | None:
        return self._last.latest_step()

    def restore_latest(self, template) -> tuple[Any, dict] | None:
        """``(state, meta)`` of the newest checkpoint restored into ``template``'s structure and
        shardings, or None when there is none. Damaged checkpoints raise :class:`CheckpointError`."""
        import orbax.checkpoint as ocp

        step = self._last.latest_step()
        if step is None:
            return None
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, template)
        try:
            out = self._last.restore(
                step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore())
            )
        except Exception as e:  # noqa: BLE001 - Orbax raises many kinds on damaged or foreign trees
            raise CheckpointError(
                f"{self.workdir / CKPT_DIR / str(step)}: cannot restore the training state "
                f"({type(e).__name__}: {str(e)[:300]}); if the model or optimiser settings changed, use a new --workdir"
            ) from None
        return out.state, dict(out.meta or {})

    def wait(self) -> None:
        self._last.wait_until_finished()
        self._best.wait_until_finished()

    def close(self) -> None:
        self.wait()
        self._last.close()
        self._best.close()


def export_model(workdir, name: str, model_cfg, params, metadata: dict) -> Path:
    """``workdir/export/<name>`` as a model directory (atomic replace); returns its path."""
    from ematch_jax.io.model_dir import save_model

    return save_model(Path(workdir) / EXPORT_DIR / name, model_cfg, params, metadata=metadata)
