"""What several commands share: the ``--device`` option and its resolution, and reading
a config that may be a study's."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from alwork.errors import AlworkError

DeviceOption = Annotated[
    Optional[str],
    typer.Option("--device", help="auto (a GPU when torch sees one, else the CPU), cpu or cuda "
                                  "(default: the config's runtime.device, else auto)."),
]
DEVICES = ("auto", "cpu", "cuda")


def resolve_runtime(runtime, device: str | None, where: str = "runtime.device", note: bool = True):
    """``(torch.device, autocast dtype or None)`` a command runs with: ``--device`` over
    ``runtime.device`` (``where`` names the latter in errors). Resolved before the command
    does anything, so ``cuda`` without a GPU is one error line and nothing is written.
    ``note``: say on stderr when ``runtime.autocast`` does not apply on this device."""
    from dataclasses import replace

    from alwork.errors import ConfigError

    if device is not None:
        if device not in DEVICES:
            raise ConfigError(f"--device: {device!r} is not one of {', '.join(map(repr, DEVICES))}")
        runtime, where = replace(runtime, device=device), "--device"
    resolved = runtime.torch_device(where)
    autocast = runtime.autocast_dtype(resolved)
    if note and runtime.autocast != "none" and autocast is None:
        typer.echo(f"note: runtime.autocast = {runtime.autocast!r} applies on CUDA only; "
                   f"training on {resolved.type} in float32", err=True)
    return resolved, autocast


def experiment_config(config: Path | None):
    """The settings of ``config`` (None: the defaults); of a study config, its experiment
    part (every table but ``[study]``, which is still checked), with a note on stderr."""
    from alwork.config.load import load_toml
    from alwork.config.settings import load_settings

    if config is None or "study" not in load_toml(config):
        return load_settings(config)
    from alwork.config.settings import check_strategy
    from alwork.study.design import load_study

    _, settings = load_study(config)
    try:
        check_strategy(settings.al)
    except AlworkError as exc:
        raise AlworkError(f"{config}: {exc}") from None
    typer.echo(f"note: {config} is a study config; using its experiment part (all but [study])", err=True)
    return settings
