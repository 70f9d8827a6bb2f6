"""`brainvla <command>`: every stage of the pipeline as its own command, plus `quickstart`.

Heavy imports happen inside the commands so `brainvla --help` is instant. Commands that need the torch policy
(train-policy, train-encoder --objective action|both, rollout with the VLA) import `vla_bridge` lazily; the
JAX core modules never import torch.

Expected user errors (a ``ValueError``: bad path, bad value, a store of another dataset, a run directory of
another run...) print one ``Error: ...`` line to stderr and exit with status 2; ``brainvla --debug <command>``
(or ``BRAINVLA_DEBUG=1``) shows the traceback instead. Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import enum
import os
from pathlib import Path
from typing import Optional

import typer
from typer.core import TyperGroup

from brainvla_jax.config import PIPELINE_PRESETS

#: Exit status of an expected user error (as click's usage errors).
USER_ERROR = 2


class _Group(TyperGroup):
    """Turns the ValueErrors of a command into one clean line and exit status 2 (tracebacks with --debug)."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except ValueError as e:
            if ctx.meta.get("brainvla_debug") or os.environ.get("BRAINVLA_DEBUG") == "1":
                raise
            typer.echo("Error: " + " ".join(str(e).split()), err=True)  # one line, whatever the message
            typer.echo("(run `brainvla --debug ...` for the traceback)", err=True)
            ctx.exit(USER_ERROR)


app = typer.Typer(cls=_Group, add_completion=False, no_args_is_help=True,
                  help="BrainVLA-JAX: brain-conditioned VLA policies, evaluated by batched causal rollouts.")


@app.callback()
def _root(ctx: typer.Context, debug: bool = typer.Option(False, "--debug", help="show tracebacks of errors"),
          logger: str = typer.Option(None, "--logger", help="training loggers beside the CSV log, comma-separated: "
                                     "auto (TensorBoard if installed; the default), tensorboard, wandb, none")):
    ctx.meta["brainvla_debug"] = debug
    if logger is not None:
        from brainvla_jax.train import loggers

        loggers.requested(logger)  # unknown names fail here, with a "did you mean"
        os.environ[loggers.ENV] = logger  # read by every training loop of this process


class Dataset(str, enum.Enum):
    h1 = "h1"
    m2 = "m2"


class SynthDataset(str, enum.Enum):
    h1 = "h1"
    m2 = "m2"
    both = "both"


class Split(str, enum.Enum):
    train = "train"
    val = "val"
    test = "test"


class Objective(str, enum.Enum):
    align = "align"
    action = "action"
    both = "both"
    poyo = "poyo"


#: The rollout modality variants (brainvla_jax.policy.MODALITIES, plus "all"); listed here so --help needs no jax.
Modality = enum.Enum("Modality", {m.replace("+", "_"): m for m in (
    "full", "neural+vision", "neural+proprio", "vision+proprio", "neural", "vision", "proprio", "all")}, type=str)

_PRESETS = " | ".join(PIPELINE_PRESETS)


def _val(x):
    return x.value if isinstance(x, enum.Enum) else x


def _check_store(cfg, store: Path) -> None:
    """The store opens and validates, and holds the preset's dataset."""
    from brainvla_jax.data.episodes import EpisodeStore

    with EpisodeStore(store) as s:
        if s.dataset != cfg.dataset:
            from brainvla_jax import datasets

            other = [p for p in PIPELINE_PRESETS if p.endswith(datasets.get_dataset(s.dataset).label.lower())]
            raise ValueError(f"--preset {cfg.name} is for dataset {cfg.dataset}, but the store {store} holds "
                             f"{s.dataset}; use a {s.dataset} preset ({', '.join(other)}) or a {cfg.dataset} store.")


def _pipeline(preset: str):
    from brainvla_jax.config import get_pipeline

    try:
        return get_pipeline(preset)
    except ValueError as e:
        raise typer.BadParameter(str(e), param_hint="--preset")


@app.command()
def synth(preset: str = typer.Option("tiny", help="simulator preset: debug | tiny | small | full"),
          out: Path = typer.Option(Path("runs/data"), help="root folder of the DANDI-shaped tree"),
          dataset: SynthDataset = typer.Option("both"),
          seed: int = typer.Option(0, min=0, help="simulator seed (deterministic)")):
    """Write synthetic FALCON-format NWB files (H1 and/or M2) from the spiking-population simulator."""
    from brainvla_jax.data import synthetic

    dataset = _val(dataset)
    ds = ("h1", "m2") if dataset == "both" else (dataset,)
    try:
        written = synthetic.write_synthetic(out, preset=preset, datasets=ds, seed=seed, progress=True)
    except ValueError as e:
        raise typer.BadParameter(str(e))
    for k, v in written.items():
        typer.echo(f"{k}: {len(v)} files under {out}")


@app.command()
def build(data: Path = typer.Option(..., help="FALCON root (DANDI download folder or `brainvla synth` output)"),
          dataset: Dataset = typer.Option(..., help="h1 (D1) or m2 (D2)"),
          out: Path = typer.Option(..., help="episode store file to write (.h5)"),
          export_frames: Optional[Path] = typer.Option(None, help="also write rendered frames (PNG per episode) here"),
          max_frames: int = typer.Option(64, min=1, help="frames per episode to export with --export-frames"),
          force: bool = typer.Option(False, help="replace a file at --out that is not an episode store")):
    """Replay recordings in MuJoCo MJX and write the VLA-compatible episode store (+ dataset_statistics.json)."""
    from brainvla_jax import report
    from brainvla_jax.stages import build as build_stage

    if not data.is_dir():
        raise ValueError(f"--data {data} is not a folder; give the FALCON root (a DANDI download or `brainvla synth` output)")
    path = build_stage.build_store(data, _val(dataset), out, progress=True, force=force)
    typer.echo(f"wrote {path}")
    if export_frames is not None:
        n = report.export_frames(path, export_frames, max_frames=max_frames)
        typer.echo(f"exported {n} frames to {export_frames}")


@app.command()
def render(store: Path = typer.Option(..., help="episode store (.h5)"),
           session: Optional[str] = typer.Option(None, help="session id (default: first session)"),
           episode: int = typer.Option(0, min=0, help="episode index within the session"),
           out: Path = typer.Option(Path("replay.gif"), help=".mp4 or .gif video, plus a strip .png beside it"),
           camera: str = typer.Option("front")):
    """Render the ground-truth replay of one episode to a video and a frame strip."""
    from brainvla_jax import report

    paths = report.render_episode(store, session, episode, out, camera=camera)
    for p in paths:
        typer.echo(f"wrote {p}")


@app.command("train-policy")
def train_policy(store: Path = typer.Option(..., help="episode store (.h5)"),
                 out: Path = typer.Option(..., help="policy checkpoint directory (OpenVLA-OFT layout)"),
                 preset: str = typer.Option("tiny-d1", help=f"pipeline preset: {_PRESETS}"),
                 base: Optional[Path] = typer.Option(None, help="local OpenVLA HF checkpoint dir (paper presets)"),
                 steps: Optional[int] = typer.Option(None, min=1, help="override the preset's stage B steps"),
                 lora: bool = typer.Option(True, help="--no-lora: frozen backbone + task heads (oracle table row 1)"),
                 resume: bool = typer.Option(False, help="continue from the newest valid checkpoint of this run in --out"),
                 force: bool = typer.Option(False, help="discard the outputs of an earlier run in --out")):
    """Stage B: LoRA-adapt the OpenVLA-OFT policy on rendered frames + language instructions."""
    from brainvla_jax.stages import policy as policy_stage

    cfg = _pipeline(preset)
    _check_store(cfg, store)
    policy_stage.train_policy(cfg, store, out, base=base, steps=steps, lora=lora, resume=resume, force=force)


@app.command("train-encoder")
def train_encoder(store: Optional[Path] = typer.Option(None, help="episode store (.h5) (stage C)"),
                  out: Path = typer.Option(..., help="encoder run directory (orbax checkpoints, logs)"),
                  preset: str = typer.Option("tiny-d1", help=f"pipeline preset: {_PRESETS}"),
                  policy: Optional[Path] = typer.Option(None, help="stage B policy dir (objective action|both)"),
                  objective: Objective = typer.Option("both"),
                  data: Optional[Path] = typer.Option(None, help="FALCON root (objective poyo: trains on Recordings)"),
                  steps: Optional[int] = typer.Option(None, min=1, help="override the preset's stage C steps"),
                  resume: bool = typer.Option(False, help="continue from the newest valid checkpoint of this run in --out"),
                  force: bool = typer.Option(False, help="discard the outputs of an earlier run in --out")):
    """Stage C (align/action/both) or the POYO baseline (objective poyo): train the spike encoder."""
    from brainvla_jax.stages import encoder as encoder_stage

    cfg = _pipeline(preset)
    objective = _val(objective)
    if store is not None:
        _check_store(cfg, store)
    if policy is not None and not policy.is_dir():
        raise ValueError(f"--policy {policy} is not a directory; give a stage B policy directory (`brainvla train-policy --out`)")
    if objective == "poyo":  # the POYO baseline, run by the baselines stage
        from brainvla_jax.stages import baselines as baselines_stage

        res = baselines_stage.train_poyo(cfg, store=store, out=out, data=data)
    else:
        res = encoder_stage.train_encoder(cfg, store=store, out=out, policy_dir=policy, objective=objective,
                                          data=data, steps=steps, resume=resume, force=force)
    if res is not None:
        typer.echo(res)


@app.command()
def rollout(store: Path = typer.Option(..., help="episode store (.h5)"),
            policy: Path = typer.Option(..., help="stage B policy dir"),
            encoder: Optional[Path] = typer.Option(None, help="stage C encoder dir (omit: oracle, language-conditioned)"),
            out: Path = typer.Option(Path("runs/rollout"), help="output folder (report, plots, videos)"),
            preset: str = typer.Option("tiny-d1", help=f"pipeline preset: {_PRESETS}"),
            split: Split = typer.Option("test"),
            modality: Modality = typer.Option("full"),
            videos: int = typer.Option(2, min=0, help="number of episodes to save as GIF + frame strip")):
    """Causal closed-loop rollouts on a split; writes R²/SR tables, plots and videos."""
    from brainvla_jax.stages import rollout as rollout_stage

    cfg = _pipeline(preset)
    _check_store(cfg, store)
    for name, d in (("--policy", policy), ("--encoder", encoder)):
        if d is not None and not d.is_dir():
            raise ValueError(f"{name} {d} is not a directory; give the run directory written by train-"
                             f"{'policy' if name == '--policy' else 'encoder'} --out")
    rollout_stage.rollout_report(cfg, store, policy, encoder, out, split=_val(split), modality=_val(modality),
                                 videos=videos)


@app.command()
def baselines(store: Path = typer.Option(..., help="episode store (.h5)"),
              out: Path = typer.Option(Path("runs/baselines")),
              preset: str = typer.Option("tiny-d1", help=f"pipeline preset: {_PRESETS}"),
              which: str = typer.Option("wiener,lstm,poyo", help="comma-separated: wiener, lstm, cyclegan, poyo, "
                                        "ndt2, nomad, spint, ndt3, or the groups default | extra | all")):
    """Train and evaluate the baselines (R² and open-loop replay SR on the test sessions)."""
    from brainvla_jax.baselines import resolve_baselines
    from brainvla_jax.stages import baselines as baselines_stage

    cfg = _pipeline(preset)
    names = resolve_baselines(which)  # ValueError (with "did you mean") -> one Error line, exit 2
    _check_store(cfg, store)
    rows = baselines_stage.run_baselines(cfg, store, out, which=names)
    for r in rows:
        typer.echo(r)


@app.command()
def sweep(spec: Path = typer.Option(..., help="sweep spec (.toml; docs/sweeps.md)"),
          out: Path = typer.Option(..., help="sweep folder: cached cells, table.csv (+ .parquet), plots")):
    """A grid over variant / data fraction / seed / config fields: K cells per vmapped program, one table."""
    from brainvla_jax.sweep import cli_main

    cli_main(spec, out)


@app.command()
def quickstart(out: Path = typer.Option(Path("runs/quickstart"), help="output folder"),
               preset: str = typer.Option("tiny", help="tiny (D1 + D2) | small (tiny with stage B on every training sample for 3,000 steps; longer, docs/method.md) | debug (seconds; for tests)"),
               datasets: str = typer.Option("h1,m2", help="comma-separated: h1, m2"),
               baselines: str = typer.Option("default", help="Table 1 baselines: default (wiener, lstm, poyo) | "
                                             "all (+ cyclegan, ndt2, nomad, spint, ndt3: up to 1,500 steps "
                                             "each with early stopping; measured 8 min on D2 and 26 min on D1 "
                                             "on a 2-core machine at load 3-7, docs/baselines.md)"
                                             " | a list"),
               parallel: Optional[bool] = typer.Option(None, "--parallel/--sequential", help="D1 and D2 side by "
                                                       "side, a process each, progress bars in "
                                                       "OUT/<ds>/quickstart.log (default: on machines of 4+ "
                                                       "CPUs; on 2 cores they only compete)")):
    """The embedded default end to end: synth → build → train-policy → train-encoder → rollout → report."""
    from brainvla_jax import pipeline
    from brainvla_jax.baselines import resolve_baselines

    try:
        which = resolve_baselines(baselines)
    except ValueError as e:
        raise typer.BadParameter(str(e), param_hint="--baselines")
    pipeline.quickstart(out, preset=preset, datasets=[d.strip() for d in datasets.split(",") if d.strip()],
                        baselines=which, parallel=parallel)


from brainvla_jax.falcon_cli import register as _register_falcon  # noqa: E402  (brainvla falcon-eval)

_register_falcon(app)

from brainvla_jax.export_cli import register as _register_export  # noqa: E402  (brainvla export)

_register_export(app)


def main():  # console script
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # JAX and torch share one GPU
    app()


if __name__ == "__main__":
    main()
