"""Stage-B recipe grid (issue 11): for each configuration, train the tiny policy on one store and score its
closed-loop oracle (true instruction) on the test sessions; one JSON line per configuration.

    python benchmarks/method_stage_b/grid.py --store runs/quickstart/h1/episodes.h5 --preset tiny-d1 \
        --out /tmp/grid "b32:stage_b_batch=32,stage_b_steps=900" "b32cos:stage_b_batch=32,stage_b_lr_schedule=cosine"

Each configuration is ``name:field=value,...`` over :class:`brainvla_jax.config.PipelineConfig` fields (parsed as
``experiments/data_efficiency.py --fixed``), plus ``seed=N`` (stage B's seed; the product's is 7) and
``init_std=S`` (the random tiny policy's initial weight std, decoder and ViTs; the product's decoder uses 0.02).
``--fp32`` keeps stage B in float32 on a GPU (the CPU's arithmetic; the product uses bf16 autocast on CUDA).
``--stage-c`` then trains stage C on that policy, rolls BrainVLA out and measures the instruction retrieval;
``--stage-c-variants "b32:stage_c_batch=32" "lam:lambda_align=0.1"`` (implies ``--stage-c``) does so once per
variant — its fields over the configuration's — so one stage-B policy serves several stage-C recipes.
``--policy DIR`` skips stage B: every configuration uses that trained policy (stage-C variants on one policy).
``--train-split`` also rolls the oracle and BrainVLA out on the training sessions (``train`` and
``brainvla_train`` in the row): a gap that is there on the training sessions too is a fitting gap, one that is
not is a cross-session one (session 17).
``--empty-oracle`` adds the oracle rolled out on the empty instruction (``rollout_empty``: what the policy's frame
and proprio alone give; session 12).
Writes ``OUT/<name>/{policy,rollout_oracle}`` and appends to ``OUT/results.jsonl`` (one row per configuration, and
with variants one more row per variant: ``name/variant``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path


#: keys of a configuration that are not PipelineConfig fields: stage B's seed (StageBConfig.seed, 7 in the
#: product) and the random policy's initial weight scale (session 18: the decoder's ``initializer_range``, 0.02 in
#: the product, and the same std for every ViT weight matrix)
STAGE_B_KEYS = ("seed", "init_std")


def parse(spec: str, base):
    """``name:field=value,...`` -> (name, the preset with those fields, the fields); ``seed`` / ``init_std``
    (:data:`STAGE_B_KEYS`) are kept in the fields and applied by :func:`stage_b_options`."""
    from experiments.data_efficiency import parse_fixed

    name, _, body = spec.partition(":")
    parts = [x for x in body.split(",") if x]
    extra = {k: float(v) for k, _, v in (x.partition("=") for x in parts) if k in STAGE_B_KEYS}
    kw = parse_fixed(",".join(x for x in parts if x.partition("=")[0] not in STAGE_B_KEYS))
    return name, dataclasses.replace(base, **kw), {**kw, **extra}


class stage_b_options:
    """Context: stage B runs with ``seed`` (StageBConfig's default) and ``init_std`` (the random policy's
    initial weights) from a configuration's fields, restored afterwards; no such field: nothing patched."""

    def __init__(self, kw: dict):
        self.seed, self.std = kw.get("seed"), kw.get("init_std")

    def __enter__(self):
        import torch
        import vla_bridge.config as vc
        import vla_bridge.stages as vs
        import vla_bridge.train as vt

        self.undo = []
        if self.seed is not None:
            orig_post = vt.StageBConfig.__post_init__
            seed = int(self.seed)

            def post(cfg):
                object.__setattr__(cfg, "seed", seed)
                orig_post(cfg)

            vt.StageBConfig.__post_init__ = post
            self.undo.append(lambda: setattr(vt.StageBConfig, "__post_init__", orig_post))
        if self.std is not None:
            std, orig_llama, orig_build = self.std, vc.VLAConfig.llama_config, vs.build_policy

            def llama_config(cfg):
                c = orig_llama(cfg)
                c.initializer_range = std
                return c

            def build_policy(cfg, **kw):
                model = orig_build(cfg, **kw)
                with torch.no_grad():
                    for n, w in model.backbone.vision_backbone.named_parameters():
                        if w.ndim == 2 and n.endswith("weight"):
                            w.normal_(0.0, std)
                return model

            vc.VLAConfig.llama_config, vs.build_policy = llama_config, build_policy
            self.undo.append(lambda: setattr(vc.VLAConfig, "llama_config", orig_llama))
            self.undo.append(lambda: setattr(vs, "build_policy", orig_build))
        return self

    def __exit__(self, *exc):
        for f in reversed(self.undo):
            f()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", required=True)
    ap.add_argument("--preset", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--fp32", action="store_true")
    ap.add_argument("--stage-c", action="store_true",
                    help="then stage C (both objectives), BrainVLA's causal rollout and the instruction retrieval")
    ap.add_argument("--empty-oracle", action="store_true",
                    help="also roll the policy out on the empty instruction (what its frame and proprio alone give)")
    ap.add_argument("--stage-c-variants", nargs="+", default=None, metavar="NAME:FIELD=VALUE,...",
                    help="stage-C recipes tried on each configuration's policy (implies --stage-c)")
    ap.add_argument("--policy", default=None,
                    help="an existing stage-B run directory: every configuration uses it (symlinked as "
                         "OUT/<name>/policy) instead of training one — for stage-C variants on one policy")
    ap.add_argument("--train-split", action="store_true",
                    help="also roll the oracle (and BrainVLA) out on the training sessions: tells a fitting gap "
                         "from a generalisation gap")
    ap.add_argument("configs", nargs="+")
    a = ap.parse_args(argv)

    from brainvla_jax.config import get_pipeline
    from brainvla_jax.stages import policy

    if a.fp32:
        import vla_bridge.train as vt

        orig = vt.StageBConfig.__post_init__

        def fp32(self):
            object.__setattr__(self, "bf16", False)
            orig(self)

        vt.StageBConfig.__post_init__ = fp32
    base = get_pipeline(a.preset)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    for spec in a.configs:
        name, cfg, kw = parse(spec, base)
        d = out / name
        t0 = time.time()
        if a.policy:
            d.mkdir(parents=True, exist_ok=True)
            if not (d / "policy").exists():
                (d / "policy").symlink_to(Path(a.policy).resolve(), target_is_directory=True)
            res = {}
        else:
            with stage_b_options(kw):
                res = policy.train_policy(cfg, a.store, d / "policy", progress=False)
        t1 = time.time()
        oracle = _rollout_scores(cfg, a.store, d, None, "rollout_oracle", "test")
        rollout_s = round(time.time() - t1, 1)
        row = dict(name=name, preset=a.preset, overrides=kw, stage_b_s=round(t1 - t0, 1), rollout_s=rollout_s,
                   best_step=res.get("best_step"), last_step=res.get("step"),
                   best_val=min((e.get("val_loss", float("inf")) for e in res.get("evals", []) or []), default=None),
                   **oracle)
        if a.train_split:
            row["train"] = _rollout_scores(cfg, a.store, d, None, "rollout_oracle_train", "train")
        if a.empty_oracle:
            row["empty_instruction"] = _empty_oracle(cfg, a.store, d)
        if a.stage_c_variants:
            _emit(out, row)  # the oracle row first: a variant that runs out of time does not lose it
            for v in a.stage_c_variants:
                vname, vcfg, vkw = parse(v, cfg)
                _emit(out, dict(row, name=f"{name}/{vname}", stage_c_overrides=vkw,
                                **_stage_c_row(vcfg, a.store, d, vname, a.train_split)))
        else:
            if a.stage_c:
                row.update(_stage_c_row(cfg, a.store, d, "", a.train_split))
            _emit(out, row)


def _empty_oracle(cfg, store, d: Path) -> dict:
    """The oracle rollout with every instruction replaced by the empty one (the policy's instruction table
    patched while it runs)."""
    import vla_bridge.policy as vp

    table = vp._instruction_table
    vp._instruction_table = lambda x: None if table(x) is None else tuple("" for _ in table(x))
    try:
        return _rollout_scores(cfg, store, d, None, "rollout_empty", "test")
    finally:
        vp._instruction_table = table


def _stage_c_row(cfg, store, d: Path, vname: str, train_split: bool = False) -> dict:
    """Stage C on ``d/policy``, BrainVLA's causal test rollout (``train_split``: and on the training sessions)
    and the retrieval (test and train)."""
    from brainvla_jax.stages import encoder

    sfx = f"_{vname}" if vname else ""
    t0 = time.time()
    encoder.stage_c(cfg, store, d / f"encoder{sfx}", d / "policy", objective="both", progress=False)
    t1 = time.time()
    brainvla = _rollout_scores(cfg, store, d, d / f"encoder{sfx}", f"rollout{sfx}", "test", "brainvla_")
    ret = {sp: encoder.instruction_retrieval(cfg, store, d / f"encoder{sfx}", d / "policy", split=sp)
           for sp in ("test", "train")}
    row = dict(stage_c_s=round(t1 - t0, 1), **brainvla, retrieval=ret)
    if train_split:
        row["brainvla_train"] = _rollout_scores(cfg, store, d, d / f"encoder{sfx}", f"rollout{sfx}_train", "train")
    return row


def _rollout_scores(cfg, store, d: Path, encoder_dir, name: str, split: str, prefix: str = "") -> dict:
    """The causal rollout of ``d/policy`` (with ``encoder_dir``: BrainVLA; None: the oracle) on ``split`` into
    ``d/name``, and its :func:`_scores`."""
    from brainvla_jax.stages import rollout

    rollout.rollout_report(cfg, store, d / "policy", encoder_dir, d / name, split=split, modality="full", videos=0,
                           progress=False)
    return _scores(_full(d / name), prefix)


def _full(rollout_dir: Path) -> dict:
    r = json.loads((rollout_dir / "rollout_full.json").read_text())
    return r[0] if isinstance(r, list) else r


def _scores(r: dict, prefix: str = "") -> dict:
    """A rollout's R², SR and per-dimension R² (rounded) under ``prefix``-ed keys."""
    out = {f"{prefix}r2": round(r["r2_mean"], 4), f"{prefix}sr": round(r["sr_mean"], 4),
           f"{prefix}per_dim_r2": [round(x, 3) for x in r["per_dim_r2"]]}
    if isinstance(r.get("per_task_sr"), dict):
        out[f"{prefix}per_task_sr"] = {k: round(v["pooled"], 3) for k, v in r["per_task_sr"].items()}
    return out


def _emit(out: Path, row: dict) -> None:
    print(json.dumps(row), flush=True)
    with open(out / "results.jsonl", "a") as f:
        f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
