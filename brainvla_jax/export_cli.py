"""`brainvla export`: an episode store as an RLDS (TFDS) dataset or a LeRobotDataset (v3.0); docs/export.md.

Registered on the CLI by :func:`register`; the work is :func:`brainvla_jax.stages.export.export_store`.
"""

from __future__ import annotations

import enum
import json
from pathlib import Path
from typing import Optional

import typer


class ExportFormat(str, enum.Enum):
    rlds = "rlds"
    lerobot = "lerobot"


def _episodes(spec: Optional[str]) -> Optional[list[int]]:
    """"0,3,5-8" -> [0, 3, 5, 6, 7, 8] (ranges inclusive); None -> every episode."""
    if spec is None:
        return None
    out = []
    for part in (p.strip() for p in spec.split(",") if p.strip()):
        lo, _, hi = part.partition("-")
        try:
            out.extend(range(int(lo), int(hi) + 1) if hi else [int(lo)])
        except ValueError:
            raise typer.BadParameter(f"expected episode indices like 0,3,5-8, got {spec!r}", param_hint="--episodes")
    return out


def export(store: Path = typer.Option(..., help="episode store (.h5)"),
           format: ExportFormat = typer.Option(..., "--format", help="rlds (TFDS layout, OpenVLA-OFT) | lerobot (v3.0)"),
           out: Path = typer.Option(..., help="new folder to write (rlds: the TFDS data_dir)"),
           episodes: Optional[str] = typer.Option(None, help="store episode indices, e.g. 0,3,5-8 (default: all)"),
           frames: bool = typer.Option(True, help="--no-frames: leave the rendered frames out"),
           preset: Optional[str] = typer.Option(None, help="pipeline preset whose render/observation size the "
                                                "frames use (default: 256 px render -> 224 px, the paper's)"),
           name: Optional[str] = typer.Option(None, help="RLDS dataset name (default brainvla_<dataset>)")):
    """Export an episode store (frames rendered on demand, proprio, actions, chunks, instructions, neural tokens)."""
    from brainvla_jax.stages.export import export_store

    res = export_store(store, format.value, out, episodes=_episodes(episodes), frames=frames, preset=preset,
                       name=name)
    typer.echo(json.dumps(res))


def register(app: typer.Typer) -> None:
    app.command("export")(export)
