"""The NWB writer of the synthetic sessions (:mod:`brainvla_jax.data.synthetic`): one :class:`SessionData` as a
FALCON-format NWB file (H1 or M2 layout, ``specs/falcon.md``) and its ground truth beside it
(``<stem>.groundtruth.npz``: generative parameters, per-bin rates; ``<stem>.groundtruth.json``: trial variants,
drift summary). Every file is written atomically (:mod:`brainvla_jax.outputs`).
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from brainvla_jax.data import splits as sp
from brainvla_jax.data.falcon import BIN, H1_DIMS
from brainvla_jax.datasets import get_dataset


@dataclass
class SessionData:
    """One simulated session before it is written (arrays on the 20 ms grid; T bins, N channels)."""

    dataset: str
    session_id: str
    split: str
    bin_times: np.ndarray  # float64 [T], file timestamps (H1 bin ends, M2 bin starts)
    position: np.ndarray  # float32 [T, D]
    velocity: np.ndarray  # float32 [T, D]
    eval_mask: np.ndarray  # bool [T]
    trial_num: np.ndarray  # float64 [T] (H1: 1-indexed trial number; M2: 0 outside trials)
    epochs: list[tuple[int, int, str]]  # H1 (start_bin, stop_bin, tag)
    trials: list[tuple[int, int, np.ndarray, int]]  # M2 (start_bin, stop_bin, tgt_loc [2], trial_num)
    spike_times: list[np.ndarray]  # N arrays, seconds, sorted
    rates: np.ndarray  # float32 [T, N] ground-truth rates (Hz) per channel
    params: dict  # ground-truth generative parameters (arrays)
    info: dict  # JSON-able: trial variants, drift summary


def _session_start(dataset: str, session_id: str) -> _dt.datetime:
    try:
        spec = get_dataset(dataset)
        if spec.session_format is not None:
            t = _dt.datetime.strptime(session_id, spec.session_format)
        else:
            t = _dt.datetime.strptime(spec.session_day(session_id), spec.day_format)
    except ValueError:
        t = _dt.datetime(2000, 1, 1)
    return t.replace(tzinfo=_dt.timezone.utc)


def _nwbfile(s: SessionData):
    from pynwb import NWBFile
    from pynwb.file import Subject

    return NWBFile(
        session_description=f"Synthetic FALCON {s.dataset.upper()}-format session (brainvla_jax.data.synthetic)",
        identifier=f"brainvla-synthetic-{s.dataset}-{s.split}-{s.session_id}",
        session_start_time=_session_start(s.dataset, s.session_id),
        session_id=s.session_id,
        subject=Subject(subject_id=sp.SUBJECT[s.dataset], description="simulated spiking population"),
    )


def write_session_nwb(path: str | Path, s: SessionData) -> Path:
    """Write one session as a FALCON-format NWB file (H1 or M2 layout, ``specs/falcon.md``)."""
    import warnings

    from pynwb import NWBHDF5IO, TimeSeries
    from pynwb.behavior import BehavioralTimeSeries

    path = Path(path)
    nwb = _nwbfile(s)
    if s.dataset == "h1":
        desc = ",".join(H1_DIMS)
        common = dict(starting_time=0.0, rate=BIN)  # rate holds the period, as FALCON H1 files do
        nwb.add_acquisition(TimeSeries(name="OpenLoopKinematics", data=s.position, unit="arbitrary",
                                       description=desc, **common))
        nwb.add_acquisition(TimeSeries(name="OpenLoopKinematicsVelocity", data=s.velocity, unit="arbitrary",
                                       description=desc, **common))
        nwb.add_acquisition(TimeSeries(name="TrialNum", data=s.trial_num.astype(np.float64), unit="trial",
                                       description="1-indexed trial number per bin", **common))
        nwb.add_acquisition(TimeSeries(name="eval_mask", data=s.eval_mask.astype(bool), unit="bool",
                                       description="Timesteps to ignore covariates (True = evaluate)", **common))
        T = len(s.bin_times)
        for a, b, tag in s.epochs:
            stop = s.bin_times[b] if b < T else s.bin_times[-1] + BIN
            nwb.add_epoch(start_time=float(s.bin_times[a]), stop_time=float(stop), tags=[tag])
        for st in s.spike_times:
            nwb.add_unit(spike_times=st)
    else:
        ts = s.bin_times
        for name, arr in (("finger_pos", s.position), ("finger_vel", s.velocity)):
            first = TimeSeries(name="index", data=arr[:, 0], unit="AU", timestamps=ts,
                               description=f"index finger {name.split('_')[1]}")
            second = TimeSeries(name="mrs", data=arr[:, 1], unit="AU", timestamps=first,
                                description=f"middle-ring-small finger {name.split('_')[1]}")
            nwb.add_acquisition(BehavioralTimeSeries(name=name, time_series=[first, second]))
        nwb.add_acquisition(TimeSeries(name="eval_mask", data=s.eval_mask.astype(bool), unit="bool",
                                       timestamps=ts, description="True = evaluate"))
        nwb.add_trial_column(name="tgt_loc", description="target [index, mrs] in [0, 1]")
        nwb.add_trial_column(name="trial_num", description="trial number")
        T = len(ts)
        for a, b, tgt, num in s.trials:
            stop = ts[b] if b < T else ts[-1] + BIN
            nwb.add_trial(start_time=float(ts[a]), stop_time=float(stop), tgt_loc=np.asarray(tgt, np.float32),
                          trial_num=int(num))
        dev = nwb.create_device(name="UtahArray", description="simulated 96-channel array")
        grp = nwb.create_electrode_group(name="array", description="simulated", location="M1", device=dev)
        for _ in range(len(s.spike_times)):
            nwb.add_electrode(group=grp, location="M1")
        obs = [[float(ts[0]), float(ts[-1] + BIN)]]
        for i, st in enumerate(s.spike_times):
            nwb.add_unit(spike_times=st, electrodes=[i], obs_intervals=obs)
    from brainvla_jax import outputs

    # a unique temporary name beside the file, renamed when complete: a kill or a full disk never leaves a
    # half-written .nwb that discover() would pick up
    with outputs.atomic_write(path, "NWB file") as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with NWBHDF5IO(str(tmp), "w") as io:
            io.write(nwb)
    return path


def write_groundtruth(nwb_path: Path, s: SessionData, save_rates: bool) -> None:
    stem = nwb_path.with_suffix("")
    arrays = {k: np.asarray(v) for k, v in s.params.items()}
    if save_rates:
        arrays["rates_hz"] = s.rates
    from brainvla_jax import outputs

    with outputs.atomic_write(f"{stem}.groundtruth.npz", "ground truth") as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)  # (a file object: np.savez would append .npz to the temporary's name)
    outputs.write_json(f"{stem}.groundtruth.json", s.info, "ground truth")


def groundtruth_paths(nwb_path: str | Path) -> tuple[Path, Path]:
    """(``.groundtruth.npz``, ``.groundtruth.json``) beside a synthetic calib file."""
    stem = Path(nwb_path).with_suffix("")
    return Path(f"{stem}.groundtruth.npz"), Path(f"{stem}.groundtruth.json")
