"""`brainvla <command>`: every stage of the pipeline as its own command, plus `quickstart`.

Heavy imports happen inside the commands so `brainvla --help` is instant. Commands that need the torch policy
(train-policy, train-encoder --objective action|both, rollout with the VLA) import `vla_bridge` lazily; the
JAX core modules never import torch.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="BrainVLA-JAX: brain-conditioned VLA policies, evaluated by batched causal rollouts.")


def _pipeline(preset: str):
    from brainvla_jax.config import get_pipeline

    try:
        return get_pipeline(preset)
    except ValueError as e:
        raise typer.BadParameter(str(e), param_hint="--preset")


@app.command()
def synth(preset: str = typer.Option("tiny", help="simulator preset: debug | tiny | full"),
          out: Path = typer.Option(Path("runs/data"), help="root folder of the DANDI-shaped tree"),
          dataset: str = typer.Option("both", help="h1 | m2 | both"),
          seed: int = typer.Option(0, help="simulator seed (deterministic)")):
    """Write synthetic FALCON-format NWB files (H1 and/or M2) from the spiking-population simulator."""
    from brainvla_jax.data import synthetic

    ds = ("h1", "m2") if dataset == "both" else (dataset,)
    try:
        written = synthetic.write_synthetic(out, preset=preset, datasets=ds, seed=seed, progress=True)
    except ValueError as e:
        raise typer.BadParameter(str(e))
    for k, v in written.items():
        typer.echo(f"{k}: {len(v)} files under {out}")


@app.command()
def build(data: Path = typer.Option(..., help="FALCON root (DANDI download folder or `brainvla synth` output)"),
          dataset: str = typer.Option(..., help="h1 (D1) | m2 (D2)"),
          out: Path = typer.Option(..., help="episode store file to write (.h5)"),
          export_frames: Optional[Path] = typer.Option(None, help="also write rendered frames (PNG per episode) here"),
          max_frames: int = typer.Option(64, help="frames per episode to export with --export-frames")):
    """Replay recordings in MuJoCo MJX and write the VLA-compatible episode store (+ dataset_statistics.json)."""
    from brainvla_jax import pipeline

    path = pipeline.build_store(data, dataset, out, progress=True)
    typer.echo(f"wrote {path}")
    if export_frames is not None:
        n = pipeline.export_frames(path, export_frames, max_frames=max_frames)
        typer.echo(f"exported {n} frames to {export_frames}")


@app.command()
def render(store: Path = typer.Option(..., help="episode store (.h5)"),
           session: Optional[str] = typer.Option(None, help="session id (default: first session)"),
           episode: int = typer.Option(0, help="episode index within the session"),
           out: Path = typer.Option(Path("replay.gif"), help=".mp4 or .gif video, plus a strip .png beside it"),
           camera: str = typer.Option("front")):
    """Render the ground-truth replay of one episode to a video and a frame strip."""
    from brainvla_jax import pipeline

    paths = pipeline.render_episode(store, session, episode, out, camera=camera)
    for p in paths:
        typer.echo(f"wrote {p}")


@app.command("train-policy")
def train_policy(store: Path = typer.Option(..., help="episode store (.h5)"),
                 out: Path = typer.Option(..., help="policy checkpoint directory (OpenVLA-OFT layout)"),
                 preset: str = typer.Option("tiny-d1", help="pipeline preset (debug, tiny-d1, tiny-d2, paper-d1, paper-d2)"),
                 base: Optional[Path] = typer.Option(None, help="local OpenVLA HF checkpoint dir (paper presets)"),
                 steps: Optional[int] = typer.Option(None, help="override the preset's stage B steps"),
                 lora: bool = typer.Option(True, help="--no-lora: frozen backbone + task heads (oracle table row 1)"),
                 resume: bool = typer.Option(False, help="continue from the latest checkpoint in --out")):
    """Stage B: LoRA-adapt the OpenVLA-OFT policy on rendered frames + language instructions."""
    from brainvla_jax import pipeline

    cfg = _pipeline(preset)
    pipeline.train_policy(cfg, store, out, base=base, steps=steps, lora=lora, resume=resume)


@app.command("train-encoder")
def train_encoder(store: Optional[Path] = typer.Option(None, help="episode store (.h5) (stage C)"),
                  out: Path = typer.Option(..., help="encoder run directory (orbax checkpoints, logs)"),
                  preset: str = typer.Option("tiny-d1", help="pipeline preset"),
                  policy: Optional[Path] = typer.Option(None, help="stage B policy dir (objective action|both)"),
                  objective: str = typer.Option("both", help="align | action | both | poyo"),
                  data: Optional[Path] = typer.Option(None, help="FALCON root (objective poyo: trains on Recordings)"),
                  steps: Optional[int] = typer.Option(None, help="override the preset's stage C steps"),
                  resume: bool = typer.Option(False, help="continue from the latest checkpoint in --out")):
    """Stage C (align/action/both) or the POYO baseline (objective poyo): train the spike encoder."""
    from brainvla_jax import pipeline

    cfg = _pipeline(preset)
    if objective not in ("align", "action", "both", "poyo"):
        raise typer.BadParameter(f"objective must be align | action | both | poyo, got {objective!r}")
    res = pipeline.train_encoder(cfg, store=store, out=out, policy_dir=policy, objective=objective, data=data,
                                 steps=steps, resume=resume)
    if res is not None:
        typer.echo(res)


@app.command()
def rollout(store: Path = typer.Option(..., help="episode store (.h5)"),
            policy: Path = typer.Option(..., help="stage B policy dir"),
            encoder: Optional[Path] = typer.Option(None, help="stage C encoder dir (omit: oracle, language-conditioned)"),
            out: Path = typer.Option(Path("runs/rollout"), help="output folder (report, plots, videos)"),
            preset: str = typer.Option("tiny-d1"),
            split: str = typer.Option("test", help="train | val | test"),
            modality: str = typer.Option("full", help="full | neural+vision | neural+proprio | vision+proprio | neural | vision | proprio | all"),
            videos: int = typer.Option(2, help="number of episodes to save as GIF + frame strip")):
    """Causal closed-loop rollouts on a split; writes R²/SR tables, plots and videos."""
    from brainvla_jax import pipeline

    cfg = _pipeline(preset)
    pipeline.rollout_report(cfg, store, policy, encoder, out, split=split, modality=modality, videos=videos)


@app.command()
def baselines(store: Path = typer.Option(..., help="episode store (.h5)"),
              out: Path = typer.Option(Path("runs/baselines")),
              preset: str = typer.Option("tiny-d1"),
              which: str = typer.Option("wiener,lstm,poyo", help="comma-separated: wiener, lstm, cyclegan, poyo, "
                                        "ndt2, nomad, spint, ndt3, or the groups default | extra | all")):
    """Train and evaluate the baselines (R² and open-loop replay SR on the test sessions)."""
    from brainvla_jax import pipeline
    from brainvla_jax.baselines import resolve_baselines

    cfg = _pipeline(preset)
    try:
        names = resolve_baselines(which)
    except ValueError as e:
        raise typer.BadParameter(str(e), param_hint="--which")
    rows = pipeline.run_baselines(cfg, store, out, which=names)
    for r in rows:
        typer.echo(r)


@app.command()
def quickstart(out: Path = typer.Option(Path("runs/quickstart"), help="output folder"),
               preset: str = typer.Option("tiny", help="tiny (D1 + D2) | debug (seconds; for tests)"),
               datasets: str = typer.Option("h1,m2", help="comma-separated: h1, m2"),
               baselines: str = typer.Option("default", help="Table 1 baselines: default (wiener, lstm, poyo) | "
                                             "all (+ cyclegan, ndt2, nomad, spint, ndt3; ~+5 min) | a list")):
    """The embedded default end to end: synth → build → train-policy → train-encoder → rollout → report."""
    from brainvla_jax import pipeline
    from brainvla_jax.baselines import resolve_baselines

    try:
        which = resolve_baselines(baselines)
    except ValueError as e:
        raise typer.BadParameter(str(e), param_hint="--baselines")
    pipeline.quickstart(out, preset=preset, datasets=[d.strip() for d in datasets.split(",") if d.strip()],
                        baselines=which)


def main():  # console script
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # JAX and torch share one GPU
    app()


if __name__ == "__main__":
    main()
