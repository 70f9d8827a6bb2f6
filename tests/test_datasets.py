"""One vocabulary per dataset (datasets.DatasetSpec) and the pipeline presets derived from it."""

import dataclasses

import numpy as np
import pytest

from brainvla_jax import datasets, envs
from brainvla_jax.config import PIPELINES, get_pipeline
from brainvla_jax.data import falcon, instructions, splits


@pytest.mark.parametrize("name,key", [("h1", "h1"), ("H1", "h1"), ("d1", "h1"), ("D2", "m2"), ("m2", "m2")])
def test_get_dataset_accepts_keys_and_paper_labels(name, key):
    spec = datasets.get_dataset(name)
    assert spec.key == key and datasets.get_dataset(spec) is spec
    with pytest.raises(ValueError, match=r"Dataset 'h3' not found\. Available: h1 \(D1\), m2 \(D2\); did you mean"):
        datasets.get_dataset("h3")


@pytest.mark.parametrize("spec", list(datasets.DATASETS.values()), ids=lambda s: s.key)
def test_spec_agrees_with_the_scene_and_the_readers(spec):
    scene = envs.get_scene(spec.scene)
    assert scene.dim == spec.action_dim == len(spec.dim_names)
    assert spec.dim_labels == scene.joint_names  # report labels are the scene's joint names
    assert len(instructions.instructions(spec.key)) == (18 if spec.key == "h1" else 17)
    assert set(spec.tasks) <= set(falcon.TASKS) and splits.DANDISET[spec.key] == spec.dandiset
    assert spec.scored_by_segment == (spec.label == "D1")
    # the recorded covariate names are what the FALCON reader falls back to (stored files stay readable)
    assert spec.dim_names == (falcon.H1_DIMS if spec.key == "h1" else falcon.M2_DIMS)


def test_session_day_and_store_meas():
    assert datasets.H1.session_day("19250108T111022") == "19250108"
    assert datasets.M2.session_day("2020-10-27-Run2") == "2020-10-27"
    assert datasets.M2.session_day("odd") == "odd"
    x = np.arange(6.0).reshape(3, 2)
    m = datasets.M2.store_meas({"x": x})
    assert set(m) == set(datasets.M2.meas_names) and np.array_equal(m["x_mrs"], x[:, 1])
    d1 = {k: np.zeros(3) for k in datasets.H1.meas_names}
    assert datasets.H1.store_meas(d1).keys() == d1.keys()


def test_presets_are_derived_per_family():
    """The D2 presets differ from their D1 family member only in name and dataset (dataclasses.replace), and the CPU
    presets' D2 also in its recipe: stage B's instruction dropout (docs/method.md, session 12), the normalisation
    (raw spike tokens and pooled statistics where D1 normalises per session: spike_norm_s, baseline_norm; session
    15) and the camera (the front one where D1 takes the workspace view; session 16); small's D2 also in stage B's
    holds (D1's small trains on them, D2's episodes have none; session 19). Both keep the paper's lambda_align (D1
    took 0.003 in sessions 13-15)."""
    cpu = {"stage_b_instruction_dropout", "spike_norm_s", "baseline_norm", "camera"}
    recipe = {"tiny-d1": cpu, "small-d1": cpu | {"stage_b_holds"}}
    for d1, d2 in (("debug", "debug-d2"), ("tiny-d1", "tiny-d2"), ("small-d1", "small-d2"), ("paper-d1", "paper-d2")):
        a, b = dataclasses.asdict(get_pipeline(d1)), dataclasses.asdict(get_pipeline(d2))
        assert {k for k in a if a[k] != b[k]} == {"name", "dataset"} | recipe.get(d1, set())
        assert (a["dataset"], b["dataset"]) == ("h1", "m2")
    assert [c.action_dim for c in PIPELINES.values()] == [7, 2] * 4


def test_poyo_batch_is_a_field_not_a_preset_name():
    paper, debug = get_pipeline("paper-d1"), get_pipeline("debug")
    assert paper.poyo_batch_size == 32 and debug.poyo_batch_size == min(32, debug.stage_c_batch) == 4
    renamed = dataclasses.replace(debug, name="paper-like-debug")
    assert renamed.poyo_batch_size == debug.poyo_batch_size  # the name selects nothing
    assert dataclasses.replace(debug, poyo_batch=16).poyo_batch_size == 16
