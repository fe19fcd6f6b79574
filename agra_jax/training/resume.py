"""Resume that cannot mix two experiments.

A rerun on a workdir resumes from its latest checkpoint. :func:`check_resume` compares the rerun's config with
the one that checkpoint was written with (:func:`agra_jax.config.saved.config_diff`: every field but those that
only say how long, how often or where to run) and the files behind ``init.vae``, ``init.target``, ``text.path``
and ``data.stats_path`` with the fingerprints it recorded (the stats file by its content hash). Any difference
stops the run before the first step, listing each change as ``field: old -> new``;
``train.allow_config_change=True`` resumes anyway and logs the same list.
"""

from __future__ import annotations

import json
import logging
import os

from agra_jax.config.errors import ConfigChangedError
from agra_jax.config.saved import config_diff, format_diff
from agra_jax.training.fingerprints import changes

log = logging.getLogger("agra_jax.train")


def latest_checkpoint(workdir: str, step: int = 0) -> str | None:
    """``WORKDIR/checkpoints/<step>`` of the highest complete step whose config reads (orbax renames a step
    directory into place only once it is written, so a listed one is complete; an unreadable one is left to the
    restore, which sets it aside), or of ``step`` when > 0 (``train.resume_step``); None when there is none."""
    root = os.path.join(workdir, "checkpoints")
    if not os.path.isdir(root):
        return None
    steps = [int(d) for d in os.listdir(root) if d.isdigit() and os.path.isdir(os.path.join(root, d, "config"))]
    for s in sorted(steps, reverse=True):
        if step > 0 and s != step:
            continue
        try:
            with open(os.path.join(root, str(s), "config", "metadata")) as fh:
                json.load(fh)
        except (OSError, ValueError):
            continue
        return os.path.join(root, str(s))
    return None


def resume_changes(config, step_dir: str, fingerprints: dict) -> list[str]:
    """The ``field: old -> new`` lines between checkpoint ``step_dir`` and a rerun with ``config`` whose inputs
    fingerprint to ``fingerprints`` (:func:`agra_jax.training.fingerprints.run_fingerprints`)."""
    with open(os.path.join(step_dir, "config", "metadata")) as fh:
        saved = json.load(fh)
    lines = format_diff(config_diff(saved, config)).splitlines()
    stats_item = os.path.join(step_dir, "stats", "metadata")
    if os.path.exists(stats_item):
        with open(stats_item) as fh:
            recorded = json.load(fh).get("fingerprints")
        if recorded is None:
            log.warning("%s records no input fingerprints (older checkpoint): input files not compared", step_dir)
        else:
            lines += [f"  {line}" for line in changes(recorded, fingerprints)]
    return lines


def check_resume(config, workdir: str, fingerprints: dict) -> None:
    """Raise :class:`ConfigChangedError` when the workdir's latest checkpoint was written with another config or
    other input files (``train.allow_config_change=True``: log the changes and go on). No checkpoint: nothing."""
    step_dir = latest_checkpoint(workdir, config.train.resume_step)
    if step_dir is None:
        return
    lines = resume_changes(config, step_dir, fingerprints)
    if not lines:
        return
    report = "\n".join(lines)
    if config.train.allow_config_change:
        log.warning("train.allow_config_change=True: resuming %s with changes:\n%s", step_dir, report)
        return
    raise ConfigChangedError(
        f"{workdir} holds a run with another config: its latest checkpoint {step_dir} differs in\n{report}\n"
        "use a new --workdir for a new experiment, or --config.train.allow_config_change=True to resume anyway"
    )
