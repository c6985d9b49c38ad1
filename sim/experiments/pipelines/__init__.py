"""The pipeline study (SPEC section 11): `composim pipelines`.

- `variants`: a scene's obstacles under one estimator pipeline, with or without the
  robot's common localisation error;
- `openloop`: one pipeline's errors, run on its truth process, measured against their
  closed forms (module coverage, emergent correlation, composed coverage, autocorrelation);
- `study`: every scene under every variant in the closed loop on matched trials, and the
  open loop of each pipeline.
"""

from sim.experiments.pipelines.study import (
    OPTIONS,
    PipelinesConfig,
    PipelineStudy,
    config_from,
    run_pipelines,
    study_rows,
)

__all__ = [
    "OPTIONS",
    "PipelineStudy",
    "PipelinesConfig",
    "config_from",
    "run_pipelines",
    "study_rows",
]
