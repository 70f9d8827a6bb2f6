"""Decoder bundles on disk: ``decoder.json`` metadata, safetensors weights and config (de)serialisation.

Shared by the JAX streaming decoders (:mod:`brainvla_jax.streaming`) and the BrainVLA bundle of
``vla_bridge.falcon_brainvla``; no torch, no jax at import.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def write_meta(d: Path, meta: dict):
    """Write a bundle's ``decoder.json`` (creating the directory)."""
    d.mkdir(parents=True, exist_ok=True)
    (d / "decoder.json").write_text(json.dumps(meta, indent=1, sort_keys=True))


def read_meta(d: str | Path) -> dict:
    """``decoder.json`` of a decoder bundle (ValueError naming the file when missing)."""
    p = Path(d) / "decoder.json"
    if not p.is_file():
        raise ValueError(f"{d}: not a decoder bundle (expected {p.name}; found "
                         f"{sorted(x.name for x in Path(d).iterdir()) if Path(d).is_dir() else 'no directory'}). "
                         "Write one with <Decoder>.save(dir).")
    return json.loads(p.read_text())


def save_arrays(path: Path, arrays: dict[str, np.ndarray]):
    """Save named arrays as one safetensors file."""
    from safetensors.numpy import save_file

    save_file({k: np.ascontiguousarray(v) for k, v in arrays.items()}, str(path))


def load_arrays(path: Path) -> dict[str, np.ndarray]:
    """The named arrays of a safetensors file written by :func:`save_arrays`."""
    from safetensors.numpy import load_file

    return load_file(str(path))


def tree_arrays(tree) -> dict[str, np.ndarray]:
    """A pytree's leaves as numpy arrays keyed by their ``jax.tree_util.keystr`` path."""
    import jax

    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {jax.tree_util.keystr(k): np.asarray(v) for k, v in flat}


def restore_tree(like, arrays: dict[str, np.ndarray], what: str):
    """``like``'s pytree with its leaves taken from ``arrays`` (by path; ValueError naming ``what`` on a missing
    key or a shape mismatch)."""
    import jax
    import jax.numpy as jnp

    flat, treedef = jax.tree_util.tree_flatten_with_path(like)
    leaves = []
    for k, v in flat:
        key = jax.tree_util.keystr(k)
        if key not in arrays:
            raise ValueError(f"{what}: weight {key} missing from the bundle (found {len(arrays)} arrays).")
        a = arrays[key]
        if tuple(a.shape) != tuple(np.shape(v)):
            raise ValueError(f"{what}: weight {key} has shape {a.shape}, the config expects {np.shape(v)}.")
        leaves.append(jnp.asarray(a, dtype=jnp.asarray(v).dtype))
    return jax.tree_util.tree_unflatten(treedef, leaves)


def poyo_config_dict(cfg) -> dict:
    """A :class:`POYOConfig` as a JSON-ready dict."""
    import dataclasses

    return dataclasses.asdict(cfg)


def poyo_config_from_dict(d: dict):
    """The inverse of :func:`poyo_config_dict`."""
    from brainvla_jax.baselines.poyo import POYOConfig

    enc = encoder_config_from_dict(d["encoder"])
    return POYOConfig(encoder=enc, out_dim=int(d["out_dim"]), n_queries=int(d["n_queries"]), bin=float(d["bin"]))


def encoder_config_from_dict(d: dict):
    """An :class:`EncoderConfig` from ``dataclasses.asdict`` output (JSON lists back to tuples)."""
    import dataclasses

    from brainvla_jax.encoder.model import EncoderConfig

    kw = {}
    for f in dataclasses.fields(EncoderConfig):
        if f.name in d:
            v = d[f.name]
            kw[f.name] = tuple(v) if isinstance(v, list) else v
    return EncoderConfig(**kw)
