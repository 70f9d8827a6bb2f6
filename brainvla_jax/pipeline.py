"""`brainvla quickstart`: the embedded default end to end, composed of the stages of :mod:`brainvla_jax.stages`.

synth → build (:mod:`~brainvla_jax.stages.build`) → baselines (:mod:`~brainvla_jax.stages.baselines`) → stage B
(:mod:`~brainvla_jax.stages.policy`) → stage C (:mod:`~brainvla_jax.stages.encoder`) → causal rollouts on the
held-out sessions (:mod:`~brainvla_jax.stages.rollout`) → Table 1 (:mod:`brainvla_jax.report`). The CLI's
per-stage commands and the experiment scripts call the same stage functions.
"""

from __future__ import annotations

import json
import os
import sys
import time
import traceback
import warnings
from pathlib import Path

from brainvla_jax import outputs, report
from brainvla_jax.stages import baselines as baselines_stage
from brainvla_jax.stages import build, encoder, policy, rollout
from brainvla_jax.stages.cache import FAMILIES


def quickstart(out, preset: str = "tiny", datasets=("h1", "m2"), progress: bool = True, seed: int = 0,
               baselines=("wiener", "lstm", "poyo"), parallel: bool | None = None) -> list[dict]:
    """synth → build → train-policy (stage B) → train-encoder (stage C) → rollout on held-out → report,
    plus the Table 1 baselines (default Wiener filter, LSTM, POYO; ``baselines="all"`` adds CycleGAN+WF,
    NDT2-style, NoMAD-inspired, SPINT, NDT3-style) on the same test sessions.

    preset "tiny" runs the pipeline presets tiny-d1 / tiny-d2 on the simulator's tiny tree ("small": small-d1 /
    small-d2 on the small tree — tiny's test sessions, every paper training session — with stage B's larger pool
    and budget, docs/method.md); "debug" is the
    seconds-scale version the tests run. Writes ``table1.md/.csv`` (Table 1 with the oracle row, and the
    instruction retrieval under it in the Markdown), ``report.json`` (rows, retrieval, timings) and per-stage
    folders.

    ``parallel`` (ours; default: with several datasets on a machine of at least :data:`PARALLEL_MIN_CPUS`
    CPUs) runs each dataset's build → baselines → stage B → stage C → rollouts in its own process, side by
    side. Each child writes its progress bars to ``OUT/<ds>/quickstart.log``; this process prints the stage
    timings as they arrive. A failing child stops the others and raises with the end of its log. Each dataset
    keeps its seeds and thread counts, so the rows agree with a sequential run's up to the float noise that two
    sequential runs also show (identical on the debug preset; docs/method.md, session 9).
    """
    from brainvla_jax import evaluate
    from brainvla_jax.config import get_pipeline
    from brainvla_jax.data import synthetic

    if preset not in ("tiny", "small", "debug"):
        raise ValueError(f"quickstart preset must be 'tiny', 'small' or 'debug', got {preset!r} (paper-scale runs use "
                         "the individual commands with --preset paper-d1/paper-d2 and real data)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.time()
    timings: dict[str, float] = {}

    def tick(name, t0):
        timings[name] = round(time.time() - t0, 1)
        if progress:
            print(_stage_line(name, timings[name]), flush=True)

    t0 = time.time()
    data = out / "data"
    synth = get_pipeline(FAMILIES[preset][datasets[0]]).synth  # one tree for both datasets
    manifest = data / "brainvla_synthetic.json"
    if not manifest.exists():
        synthetic.write_synthetic(data, preset=synth, datasets=tuple(datasets), seed=seed, progress=progress)
    else:  # reuse a tree only if it is this preset's: small and tiny share their test sessions, not their training
        had = json.loads(manifest.read_text()).get("preset", {}).get("name")
        if had != synth:
            raise ValueError(f"{data} holds the {had!r} synthetic tree, but --preset {preset} trains on the {synth!r} "
                             f"one; use another --out, or remove {data} to write it anew.")
    tick("synth", t0)
    if parallel is None:
        parallel = len(datasets) > 1 and (os.cpu_count() or 1) >= PARALLEL_MIN_CPUS
    if parallel and len(datasets) > 1:
        per_ds = _datasets_in_parallel(preset, data, out, list(datasets), baselines, progress, timings)
    else:
        per_ds = {ds: _dataset_rows(get_pipeline(FAMILIES[preset][ds]), data, ds, out / ds, baselines, progress, tick)
                  for ds in datasets}
    rows = [r for ds in datasets for r in per_ds[ds][0]]
    retrieval = {ds: per_ds[ds][1] for ds in datasets}
    timings["total"] = round(time.time() - t_all, 1)
    for r in rows:
        r["dataset"] = report.LABEL.get(r["dataset"], r["dataset"])
    md, csv = evaluate.write_table(rows, out, "table1", title="Table 1 on the embedded default (synthetic FALCON, tiny VLA)")
    outputs.write_text(md, md.read_text() + retrieval_markdown(retrieval), "report table")
    evaluate.save_json(dict(rows=rows, retrieval=retrieval, timings=timings, preset=preset), out / "report.json")
    report.plot_table1(rows, out / "table1.png")
    report.loss_curves({ds: out / ds for ds in datasets}, out / "loss_curves.png",
                       title="training curves (baselines, stage B, stage C)")
    print(md.read_text())
    print(f"[quickstart] total {timings['total']:.0f} s; outputs in {out}")
    return rows


def _stage_line(stage: str, seconds: float) -> str:
    """The line printed when a stage ends ("[quickstart] h1 stage B: 161.4 s"), in this process or a child's log."""
    return f"[quickstart] {stage}: {seconds:.1f} s"


def _dataset_rows(cfg, data: Path, ds: str, d: Path, baselines, progress: bool, tick) -> tuple[list[dict], dict]:
    """One dataset of the quickstart: its store, baselines, stage B, stage C, causal rollouts of BrainVLA and
    of the oracle (rows), and the encoder's instruction retrieval."""
    t0 = time.time()
    store = d / "episodes.h5"
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*sessions not found.*")  # tiny trees hold a subset
        build.build_store(data, ds, store, progress=progress)
    tick(f"{ds} build", t0)
    t0 = time.time()
    rows = baselines_stage.run_baselines(cfg, store, d / "baselines", which=baselines, progress=progress)
    tick(f"{ds} baselines", t0)
    t0 = time.time()
    policy.train_policy(cfg, store, d / "policy", progress=progress)
    tick(f"{ds} stage B", t0)
    t0 = time.time()
    encoder.stage_c(cfg, store, d / "encoder", d / "policy", objective="both", progress=progress)
    tick(f"{ds} stage C", t0)
    t0 = time.time()
    rows += rollout.rollout_report(cfg, store, d / "policy", d / "encoder", d / "rollout", split="test",
                                   modality="full", videos=1, progress=progress)
    tick(f"{ds} causal rollout", t0)
    t0 = time.time()
    oracle_rows, retrieval = oracle_and_retrieval(cfg, store, d / "policy", d / "encoder", d / "rollout_oracle",
                                                  progress)
    tick(f"{ds} oracle rollout + retrieval", t0)
    return rows + oracle_rows, retrieval


#: (ours) quickstart runs its datasets side by side by default from this many CPUs on. One dataset's stages keep
#: ~1.6 of 2 cores busy (torch's stage B ~1.9, the JAX baselines ~1.4), so on 2 cores two datasets only compete:
#: measured on the 2-core machine (2026-12-21), each ran its baselines 1.9-2.1x and its stage B 1.7-2.1x slower
#: than alone, no faster in all (docs/benchmarks.md).
PARALLEL_MIN_CPUS = 4

#: The per-dataset work of a parallel quickstart, as "module:function" (a fresh interpreter imports it by name).
DATASET_JOB = "brainvla_jax.pipeline:_dataset_rows"


def _datasets_in_parallel(preset: str, data: Path, out: Path, datasets: list[str], baselines, progress: bool,
                          timings: dict, job: str = DATASET_JOB) -> dict[str, tuple[list[dict], dict]]:
    """Run ``job`` for every dataset at once, each in its own interpreter (``python -m brainvla_jax.pipeline``:
    nothing of this process is re-imported, so a user's script needs no ``__main__`` guard); {ds: (rows,
    retrieval)}. A child's output (progress bars, warnings) goes to ``OUT/<ds>/quickstart.log``; its messages —
    each stage's time, then the rows or the error — come back as JSON lines on a pipe of their own. Stage timings
    land in ``timings`` ("h1 stage B": seconds). A child that fails, or exits without a word (killed, out of
    memory), stops the others and raises with the end of its log."""
    import json
    import selectors
    import subprocess

    env = dict(os.environ)
    # torch's OpenMP threads sleep instead of spinning while they wait (two processes share the cores; the
    # numbers are unchanged: the thread counts are those of a single process)
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    sel, procs = selectors.DefaultSelector(), {}
    if progress:
        logs = ", ".join(str(out / ds / "quickstart.log") for ds in datasets)
        print(f"[quickstart] {' and '.join(datasets)} side by side, one process each; progress bars in {logs}",
              flush=True)
    done: dict[str, tuple[list[dict], dict]] = {}
    try:
        for ds in datasets:
            (out / ds).mkdir(parents=True, exist_ok=True)
            r, w = os.pipe()
            spec = dict(job=job, preset=preset, data=str(data), ds=ds, out=str(out / ds), baselines=list(baselines),
                        progress=progress, fd=w, parent=os.getpid())
            try:
                with open(out / ds / "quickstart.log", "wb") as log:
                    procs[ds] = subprocess.Popen([sys.executable, "-m", "brainvla_jax.pipeline", json.dumps(spec)],
                                                 stdout=log, stderr=subprocess.STDOUT, pass_fds=(w,), env=env)
            except BaseException:  # no child to hand the pipe to: close both ends (the others close below)
                os.close(r)
                raise
            finally:
                os.close(w)
            sel.register(os.fdopen(r, "r"), selectors.EVENT_READ, ds)
        while sel.get_map():
            for key, _ in sel.select(timeout=5.0):
                ds, line = key.data, key.fileobj.readline()
                if not line:  # end of the pipe: the child has exited
                    sel.unregister(key.fileobj)
                    key.fileobj.close()
                    if ds not in done:
                        _child_failed(out, ds, f"the process exited with code {procs[ds].wait()}")
                    continue
                msg = json.loads(line)
                if "tick" in msg:
                    timings[msg["tick"]] = msg["seconds"]  # the stage names carry the dataset ("h1 stage B")
                    if progress:
                        print(_stage_line(msg["tick"], msg["seconds"]), flush=True)
                elif "error" in msg:
                    _child_failed(out, ds, msg["error"])
                else:
                    done[ds] = (msg["rows"], msg["retrieval"])
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.terminate()
        for p in procs.values():
            try:
                p.wait(timeout=60)
            except subprocess.TimeoutExpired:  # a child that ignores SIGTERM
                p.kill()
                p.wait()
        for key in list(sel.get_map().values()):
            key.fileobj.close()
    return done


def _child_failed(out: Path, ds: str, why: str):
    log = out / ds / "quickstart.log"
    tail = log.read_text(errors="replace").splitlines()[-15:] if log.exists() else []
    raise RuntimeError(f"quickstart: dataset {ds} failed ({why}); the other datasets were stopped. Its log, "
                       f"{log}, ends with:\n" + "\n".join(tail))


def _die_with_parent(parent: int):
    """Linux: have the kernel send this child SIGTERM when its parent dies — a parent killed outright (SIGTERM
    from a scheduler, SIGKILL) cannot stop its children itself, and they would train on, orphaned."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        try:
            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))  # 1 = PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:  # the parent was gone before that took effect
        sys.exit(1)


def _child_main(spec_json: str):
    """A child of :func:`_datasets_in_parallel`: run ``spec["job"]`` for one dataset, messages on fd ``spec["fd"]``."""
    import importlib
    import json

    from brainvla_jax import evaluate
    from brainvla_jax.config import get_pipeline

    spec = json.loads(spec_json)
    _die_with_parent(spec["parent"])
    pipe = os.fdopen(spec["fd"], "w")
    module, name = spec["job"].split(":")
    job = getattr(importlib.import_module(module), name)

    def send(**msg):
        pipe.write(json.dumps(evaluate._jsonable(msg)) + "\n")
        pipe.flush()

    def tick(stage, t0):
        secs = round(time.time() - t0, 1)
        print(_stage_line(stage, secs), flush=True)
        send(tick=stage, seconds=secs)

    ds = spec["ds"]
    try:
        rows, retrieval = job(get_pipeline(FAMILIES[spec["preset"]][ds]), Path(spec["data"]), ds, Path(spec["out"]),
                              tuple(spec["baselines"]), spec["progress"], tick)
    except BaseException as e:  # noqa: BLE001  (told to the parent, which raises)
        traceback.print_exc()
        send(error=f"{type(e).__name__}: {e}")
        sys.exit(1)
    send(rows=rows, retrieval=retrieval)


#: Table 1's label of the stage-B policy given the true instruction: the upper bound BrainVLA is aligned towards.
ORACLE = "Oracle (stage B, true instruction)"


def oracle_and_retrieval(cfg, store: Path, policy_dir: Path, encoder_dir: Path, out: Path,
                         progress: bool = False) -> tuple[list[dict], dict]:
    """The oracle row (issue 11: the trained stage-B policy conditioned on the *true* instruction, rolled out
    causally on the same test episodes as BrainVLA, report into ``out``) and the instruction retrieval of the
    trained stage-C encoder ({split: top-1/top-5/n/chance} for the held-out test split and, to show how much of
    the gap is cross-session drift, the training split). Reuses the trained models; trains nothing."""
    rows = rollout.rollout_report(cfg, store, policy_dir, None, out, split="test", videos=0, progress=progress,
                                  method=ORACLE)
    retrieval = {split: encoder.instruction_retrieval(cfg, store, encoder_dir, policy_dir, split=split)
                 for split in ("test", "train")}
    return rows, retrieval


def retrieval_markdown(retrieval: dict) -> str:
    """The retrieval lines under Table 1: one row per dataset, held-out (test) and training top-1 / top-5."""
    lines = ["", "Instruction retrieval from neural embeddings (stage C encoder; cosine ranking against every "
             "instruction of the dataset):", "",
             "| dataset | test top-1 | test top-5 | train top-1 | train top-5 | instructions | chance top-1 |",
             "|---|---|---|---|---|---|---|"]
    for ds, r in retrieval.items():
        te, tr = r["test"], r["train"]
        lines.append(f"| {report.LABEL.get(ds, ds)} | {te['top1']:.2f} | {te['top5']:.2f} | {tr['top1']:.2f} | "
                     f"{tr['top5']:.2f} | {te['n_instructions']} | {te['chance_top1']:.2f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":  # a dataset of a parallel quickstart (_datasets_in_parallel)
    _child_main(sys.argv[1])
