"""The pipeline's stages, one module each (docs/architecture.md): ``build`` (episode store and its readers),
``baselines`` (Table 1 baselines), ``policy`` (stage B), ``encoder`` (stage C), ``rollout`` (causal rollouts,
``score_rollouts``, the rollout report) and ``cache`` (cached stage runners shared by the experiment scripts).

The CLI, ``quickstart`` (:mod:`brainvla_jax.pipeline`) and the experiment scripts call these functions; the
torch policy is imported from :mod:`vla_bridge` inside the functions that need it.
"""
