"""`brainvla falcon-eval`: our decoders scored by FALCON's own evaluator beside our metrics.

Registered on the CLI by :func:`register`; the work is :func:`vla_bridge.falcon.falcon_eval` (imported inside
the command: FALCON's evaluator imports torch, the JAX core does not).
"""

from __future__ import annotations

import enum
import json
from pathlib import Path
from typing import Optional

import typer


class Decoder(str, enum.Enum):
    wiener = "wiener"
    lstm = "lstm"
    poyo = "poyo"
    brainvla = "brainvla"


class HeldSplit(str, enum.Enum):
    held_in = "held_in"
    held_out = "held_out"


class FalconDataset(str, enum.Enum):
    h1 = "h1"
    m2 = "m2"


def falcon_eval(decoder: Decoder = typer.Option(..., help="wiener | lstm | poyo | brainvla"),
                data: Path = typer.Option(..., help="FALCON root (DANDI download folder or `brainvla synth` output)"),
                split: HeldSplit = typer.Option(HeldSplit.held_in, help="held_in: FALCON's minival files; "
                                                "held_out: the held-out calib files (FALCON's held-out eval "
                                                "data exist only on EvalAI)"),
                dataset: FalconDataset = typer.Option(FalconDataset.h1, help="h1 | m2 (ignored with --bundle)"),
                bundle: Optional[Path] = typer.Option(None, help="decoder bundle (save(dir)); default: train "
                                                      "the baseline on the held-in calib sessions of --data"),
                preset: str = typer.Option("debug", help="pipeline preset for the training budgets"),
                save: Optional[Path] = typer.Option(None, help="write the trained decoder's bundle here"),
                batch_size: int = typer.Option(1, help="sessions streamed side by side"),
                json_out: Optional[Path] = typer.Option(None, "--json", help="also write the results as JSON")):
    """Stream recordings bin by bin through FALCON's evaluator; print its R² beside ours."""
    try:
        from vla_bridge import falcon
    except ModuleNotFoundError as e:  # the official package missing: the CLI's one-line error with the fix
        if e.name != "falcon_challenge":
            raise
        raise ValueError(str(e)) from e

    res = falcon.falcon_eval(decoder.value, data, split.value, dataset=dataset.value, preset=preset,
                             bundle=bundle, save=save, batch_size=batch_size)
    typer.echo(falcon.format_report(res, decoder.value, split.value))
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(res, indent=1, default=float))


def register(app: typer.Typer) -> None:
    app.command("falcon-eval")(falcon_eval)
