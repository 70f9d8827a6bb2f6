"""RLDS on disk as TensorFlow Datasets lays it out, written without TensorFlow (what `brainvla export --format
rlds` writes; docs/export.md).

A TFDS dataset directory ``<data_dir>/<name>/<version>/`` holds ``dataset_info.json`` (the ``DatasetInfo`` proto
as JSON: name, version, file format, splits with their shard lengths), ``features.json`` (the feature tree:
``FeaturesDict`` / ``Dataset`` / ``Tensor`` / ``Image`` / ``Text`` / ``Scalar`` as TFDS serialises them) and the
TFRecord shards ``<name>-<split>.tfrecord-00000-of-0000N``. One record is one episode: a serialized
``tf.train.Example`` whose keys are the flattened feature paths (``steps/observation/image``, ``steps/action``,
``episode_metadata/session``); a step feature holds the values of every step in order (TFDS's encoding of a
``Dataset`` feature), so ``steps/action`` of a T-step episode is a float list of T·D values. Booleans and
integers are int64 lists, floats float32 lists, images their PNG bytes, text UTF-8 bytes.

The protobuf wire format and the TFRecord framing (length, masked CRC32C of the length, data, masked CRC32C of
the data) are written here by hand (a few lines; no TensorFlow, no generated protobuf classes).
:func:`read_records` / :func:`parse_example` are our own reader (CRC-checked), used where TFDS is absent; the
tests read exports back with TFDS's own parser when it is installed.
"""

from __future__ import annotations

import dataclasses
import json
import os
import struct
from pathlib import Path
from typing import Iterable, Iterator, Literal

import numpy as np

Kind = Literal["tensor", "image", "text", "scalar"]


@dataclasses.dataclass(frozen=True)
class Feature:
    """One leaf of the feature tree. shape: per step (or per episode for metadata); dtype: a numpy dtype name
    (``uint8`` for images, ``string`` for text)."""

    kind: Kind
    shape: tuple[int, ...] = ()
    dtype: str = "float32"
    doc: str = ""


# -- crc32c (Castagnoli), masked as TFRecord wants it ----------------------------------------------------------
def _table() -> list[int]:
    out = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0x82F63B78 if c & 1 else c >> 1
        out.append(c)
    return out


_TABLE = _table()


def _crc32c_py(data: bytes) -> int:
    c = 0xFFFFFFFF
    t = _TABLE
    for b in data:
        c = t[(c ^ b) & 0xFF] ^ (c >> 8)
    return c ^ 0xFFFFFFFF


def crc32c(data: bytes) -> int:
    """CRC32C of ``data`` (google-crc32c's C code when installed, else pure Python).

    >>> hex(crc32c(b"123456789"))
    '0xe3069283'
    """
    try:
        import google_crc32c
    except ImportError:
        return _crc32c_py(bytes(data))
    return int(google_crc32c.value(bytes(data)))


def masked_crc(data: bytes) -> int:
    c = crc32c(data)
    return (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF


# -- protobuf wire format --------------------------------------------------------------------------------------
def _varint(n: int) -> bytes:
    n &= (1 << 64) - 1
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _varints(values) -> bytes:
    """Packed varints of int64 values (vectorised: exports hold millions of token ints)."""
    u = np.ascontiguousarray(values, np.int64).reshape(-1).view(np.uint64)
    if u.size == 0:
        return b""
    top = int(u.max())
    if top < 0x80:  # token types, masks, small ids: one byte each
        return u.astype(np.uint8).tobytes()
    width = (top.bit_length() + 6) // 7  # groups of 7 bits the largest value needs (10 for negatives)
    groups = ((u[:, None] >> (np.arange(width, dtype=np.uint64) * np.uint64(7))) & np.uint64(0x7F)).astype(np.uint8)
    nz = groups != 0
    nbytes = np.where(nz.any(1), width - np.argmax(nz[:, ::-1], axis=1), 1)
    k = np.arange(width)[None, :]
    groups |= ((k < nbytes[:, None] - 1).astype(np.uint8) << 7)
    return groups[k < nbytes[:, None]].tobytes()


def _field(num: int, payload: bytes) -> bytes:
    return _varint((num << 3) | 2) + _varint(len(payload)) + payload


def _feature(kind: str, values) -> bytes:
    if kind == "bytes":
        return _field(1, b"".join(_field(1, bytes(v)) for v in values))
    if kind == "float":
        a = np.ascontiguousarray(values, "<f4").reshape(-1)
        return _field(2, _field(1, a.tobytes()) if a.size else b"")
    if kind == "int64":
        a = np.asarray(values).reshape(-1)
        return _field(3, _field(1, _varints(a)) if a.size else b"")
    raise ValueError(f"tf.train.Feature kind must be bytes, float or int64, got {kind!r}")


def encode_example(features: dict[str, tuple[str, object]]) -> bytes:
    """A serialized ``tf.train.Example`` of ``{key: (kind, values)}`` (kind: bytes | float | int64)."""
    body = b"".join(_field(1, _field(1, k.encode()) + _field(2, _feature(*features[k]))) for k in sorted(features))
    return _field(1, body)


def _fields(buf: bytes) -> Iterator[tuple[int, int, object]]:
    i, n = 0, len(buf)
    while i < n:
        key, i = _read_varint(buf, i)
        num, wt = key >> 3, key & 7
        if wt == 0:
            v, i = _read_varint(buf, i)
        elif wt == 2:
            ln, i = _read_varint(buf, i)
            v, i = buf[i:i + ln], i + ln
        elif wt == 5:
            v, i = buf[i:i + 4], i + 4
        elif wt == 1:
            v, i = buf[i:i + 8], i + 8
        else:
            raise ValueError(f"protobuf wire type {wt} is not used by tf.train.Example (corrupt record?)")
        yield num, wt, v


def _read_varint(buf: bytes, i: int) -> tuple[int, int]:
    shift = out = 0
    while True:
        b = buf[i]
        i += 1
        out |= (b & 0x7F) << shift
        if not b & 0x80:
            return out, i
        shift += 7


def _unpack_varints(buf: bytes) -> np.ndarray:
    """Packed varints -> int64 (vectorised over values; a loop over the ≤ 10 byte positions)."""
    b = np.frombuffer(buf, np.uint8)
    ends = np.nonzero(b < 0x80)[0]
    if len(ends) == 0:
        return np.zeros(0, np.int64)
    starts = np.concatenate([[0], ends[:-1] + 1])
    n = ends - starts + 1
    out = np.zeros(len(ends), np.uint64)
    for j in range(int(n.max())):
        m = n > j
        out[m] |= (b[starts[m] + j] & 0x7F).astype(np.uint64) << np.uint64(7 * j)
    return out.view(np.int64)


def parse_example(record: bytes) -> dict[str, object]:
    """Our reader of a serialized ``tf.train.Example``: {key: list[bytes] | float32 array | int64 array}."""
    out = {}
    for _, _, feats in _fields(record):
        for _, _, entry in _fields(feats):
            key, value = None, b""
            for num, _, v in _fields(entry):
                key, value = (v.decode(), value) if num == 1 else (key, v)
            for kind, _, lst in _fields(value):
                vals = [v for _, _, v in _fields(lst)]
                if kind == 1:
                    out[key] = vals
                elif kind == 2:
                    out[key] = np.concatenate([np.frombuffer(v, "<f4") for v in vals]) if vals else np.zeros(0, np.float32)
                else:
                    out[key] = (np.concatenate([_unpack_varints(v) if isinstance(v, bytes) else np.array([v], np.uint64).view(np.int64)
                                                for v in vals]) if vals else np.zeros(0, np.int64))
            out.setdefault(key, [])
    return out


# -- TFRecord framing ------------------------------------------------------------------------------------------
def frame_record(data: bytes) -> bytes:
    n = struct.pack("<Q", len(data))
    return n + struct.pack("<I", masked_crc(n)) + data + struct.pack("<I", masked_crc(data))


def read_records(path: str | Path) -> Iterator[bytes]:
    """The records of a TFRecord file, CRCs checked (a corrupt file raises a ValueError naming it)."""
    with open(path, "rb") as f:
        while True:
            head = f.read(12)
            if not head:
                return
            if len(head) < 12:
                raise ValueError(f"TFRecord {path}: truncated record header")
            n, crc = struct.unpack("<QI", head)
            if masked_crc(head[:8]) != crc:
                raise ValueError(f"TFRecord {path}: length CRC mismatch (corrupt file)")
            data, tail = f.read(n), f.read(4)
            if len(data) < n or len(tail) < 4 or masked_crc(data) != struct.unpack("<I", tail)[0]:
                raise ValueError(f"TFRecord {path}: data CRC mismatch or truncated record (corrupt file)")
            yield data


# -- features.json / dataset_info.json -------------------------------------------------------------------------
_TFDS = "tensorflow_datasets.core.features."


def _leaf_json(f: Feature) -> dict:
    dims = {"dimensions": [str(d) for d in f.shape]} if f.shape else {}
    if f.kind == "image":
        return {"pythonClassName": _TFDS + "image_feature.Image",
                "image": {"shape": dims, "dtype": "uint8", "encodingFormat": "png"}}
    if f.kind == "text":
        return {"pythonClassName": _TFDS + "text_feature.Text", "text": {}}
    cls = "scalar.Scalar" if f.kind == "scalar" else "tensor_feature.Tensor"
    return {"pythonClassName": _TFDS + cls, "tensor": {"shape": dims, "dtype": f.dtype, "encoding": "none"}}


def _tree_json(tree: dict) -> dict:
    feats = {k: _tree_json(v) if isinstance(v, dict) else _leaf_json(v) for k, v in tree.items()}
    return {"pythonClassName": _TFDS + "features_dict.FeaturesDict", "featuresDict": {"features": feats}}


def features_json(steps: dict, episode_metadata: dict) -> dict:
    """TFDS's features.json of ``{"steps": Dataset(steps), "episode_metadata": episode_metadata}``."""
    steps_json = {"pythonClassName": _TFDS + "dataset_feature.Dataset",
                  "sequence": {"feature": _tree_json(steps), "length": "-1"}}
    top = {"steps": steps_json, "episode_metadata": _tree_json(episode_metadata)}
    return {"type": _TFDS.rstrip(".") + ".features_dict.FeaturesDict",
            "content": {"features": top}, "proto_cls": "tensorflow_datasets.FeaturesDict"}


def flatten(tree: dict, prefix: str = "") -> dict[str, Feature]:
    out = {}
    for k, v in tree.items():
        out.update(flatten(v, f"{prefix}{k}/") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def _wire(f: Feature, values, n: int, key: str) -> tuple[str, object]:
    """(kind, values) of one flattened feature, checked against its spec (n: steps, or 1 for metadata)."""
    if f.kind in ("image", "text"):
        vals = [v.encode() if isinstance(v, str) else v for v in values]
        if len(vals) != n:
            raise ValueError(f"RLDS feature {key!r}: expected {n} values, got {len(vals)}")
        return "bytes", vals
    a = np.asarray(values)
    if a.shape != (n, *f.shape) and not (n == 1 and a.shape == tuple(f.shape)):
        raise ValueError(f"RLDS feature {key!r}: expected shape {(n, *f.shape)}, got {a.shape}")
    if np.issubdtype(np.dtype(f.dtype), np.floating):
        return "float", a.astype(np.float32)
    return "int64", a.astype(np.int64)


class RLDSWriter:
    """Writes episodes into ``<data_dir>/<name>/<version>/``; :meth:`close` writes the shards' final names and
    the two JSON files. ``shard_mb``: a new shard starts once one holds that much."""

    def __init__(self, data_dir, name: str, steps: dict, episode_metadata: dict, version: str = "1.0.0",
                 description: str = "", shard_mb: float = 256.0):
        self.dir = Path(data_dir) / name / version
        self.dir.mkdir(parents=True, exist_ok=True)
        self.name, self.version, self.description = name, version, description
        self.steps, self.meta = steps, episode_metadata
        self._flat_steps, self._flat_meta = flatten(steps), flatten(episode_metadata)
        self.shard_bytes = int(shard_mb * 2**20)
        self._shards: dict[str, list[list]] = {}  # split -> [[tmp path, n episodes, bytes]]
        self._files: dict[str, object] = {}

    def add(self, split: str, steps: dict[str, object], metadata: dict[str, object]) -> None:
        """One episode: ``steps`` {flattened step key: values of every step}, ``metadata`` {key: value}."""
        n = len(next(iter(steps.values())))
        feats = {}
        for key, f in self._flat_steps.items():
            if key not in steps:
                raise ValueError(f"RLDS episode lacks step feature {key!r} (has {sorted(steps)})")
            feats[f"steps/{key}"] = _wire(f, steps[key], n, key)
        for key, f in self._flat_meta.items():
            v = metadata[key]
            feats[f"episode_metadata/{key}"] = _wire(f, [v] if f.kind in ("text", "image") else v, 1, key)
        rec = frame_record(encode_example(feats))
        shards = self._shards.setdefault(split, [])
        if not shards or shards[-1][2] >= self.shard_bytes:
            if split in self._files:
                self._files[split].close()
            tmp = self.dir / f".{self.name}-{split}.tfrecord-{len(shards):05d}.partial"
            shards.append([tmp, 0, 0])
            self._files[split] = open(tmp, "wb")
        self._files[split].write(rec)
        shards[-1][1] += 1
        shards[-1][2] += len(rec)

    def close(self) -> Path:
        for f in self._files.values():
            f.flush()
            os.fsync(f.fileno())
            f.close()
        splits = []
        for split, shards in self._shards.items():
            for i, (tmp, _, _) in enumerate(shards):
                os.replace(tmp, self.dir / f"{self.name}-{split}.tfrecord-{i:05d}-of-{len(shards):05d}")
            splits.append({"name": split, "shardLengths": [str(s[1]) for s in shards],
                           "numBytes": str(sum(s[2] for s in shards)),
                           "filepathTemplate": "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}"})
        info = {"name": self.name, "version": self.version, "description": self.description,
                "fileFormat": "tfrecord", "moduleName": "brainvla_jax.data.rlds", "splits": splits,
                "releaseNotes": {self.version: "written by `brainvla export --format rlds`"}}
        (self.dir / "dataset_info.json").write_text(json.dumps(info, indent=1))
        (self.dir / "features.json").write_text(json.dumps(features_json(self.steps, self.meta), indent=1))
        return self.dir


def read_episodes(builder_dir: str | Path, split: str) -> Iterable[dict[str, object]]:
    """Our reader: the parsed examples of one split of a directory this module wrote (no TFDS needed)."""
    d = Path(builder_dir)
    info = json.loads((d / "dataset_info.json").read_text())
    for sp in info["splits"]:
        if sp["name"] == split:
            n = len(sp["shardLengths"])
            for i in range(n):
                for rec in read_records(d / f"{info['name']}-{split}.tfrecord-{i:05d}-of-{n:05d}"):
                    yield parse_example(rec)
            return
    raise ValueError(f"RLDS dataset {d} has no split {split!r}; splits: {[s['name'] for s in info['splits']]}")
