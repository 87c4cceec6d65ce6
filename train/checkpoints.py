"""Orbax checkpoints of a training run: state (params, optimizer, step, RNG) + iterator position.

    ckpt = Checkpoints(workdir / "checkpoints", keep=3)
    ckpt.save(step, state, {"epoch": e, "index": i})     # atomic (orbax writes, then renames)
    state, meta = ckpt.restore(template_state)           # latest; None if there is none
    state, meta, step, skipped = ckpt.restore_intact(template_state)   # newest readable step

Orbax keeps the last `keep` steps and never leaves a half-written step visible; a step
damaged afterwards (a truncated file) is skipped by `restore_intact` in favour of an older one.
"""
from __future__ import annotations

from pathlib import Path

import jax
import orbax.checkpoint as ocp


class Checkpoints:
    """Checkpoint directory of one run. directory: created if missing; keep: last N kept."""

    def __init__(self, directory: str | Path, keep: int = 3):
        self.directory, self.keep = Path(directory).absolute(), keep
        self.manager = ocp.CheckpointManager(
            self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True,
                                                                 enable_async_checkpointing=False))

    def save(self, step: int, state, meta: dict) -> None:
        """Saves state (any pytree of arrays) and meta (JSON) as checkpoint `step`."""
        self.manager.save(int(step), args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                                             meta=ocp.args.JsonSave(meta)), force=True)
        self.manager.wait_until_finished()

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self.manager.all_steps())

    def restore(self, template, step: int | None = None):
        """(state shaped like `template`, meta) of `step` (default latest), or None if none exists."""
        step = self.manager.latest_step() if step is None else step
        if step is None:
            return None
        abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, template)
        out = self.manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract),
                                                                 meta=ocp.args.JsonRestore()))
        return out["state"], out["meta"]

    def restore_intact(self, template):
        """The newest step that restores: (state, meta, step, skipped), skipped = [(step, reason)]
        of newer steps that failed; those are moved to <directory>_damaged/ (kept for a look,
        out of the way of the steps training saves again). Raises RuntimeError when no step is
        readable (or none exists)."""
        import shutil

        skipped = []
        for step in sorted(self.all_steps(), reverse=True):
            try:
                state, meta = self.restore(template, step)
                break
            except Exception as e:  # orbax / tensorstore raise many types for damaged files
                first = str(e).strip().splitlines()[0][:160] if str(e).strip() else ""
                skipped.append((step, f"{type(e).__name__}: {first}"))
        else:
            raise RuntimeError(f"no readable checkpoint in {self.directory}: "
                               + ("; ".join(f"step {s}: {r}" for s, r in skipped) or "none saved"))
        if skipped:
            aside = self.directory.with_name(self.directory.name + "_damaged")
            aside.mkdir(exist_ok=True)
            for bad, _ in skipped:
                shutil.move(str(self.directory / str(bad)), str(aside / f"{bad}-{len(list(aside.iterdir()))}"))
            self.manager.close()
            self.__init__(self.directory, self.keep)
        return state, meta, step, skipped

    def close(self) -> None:
        self.manager.close()
