"""The benchmark's version: what a dataset, an evaluation and a table were made with.

A version fixes the scenes (the tasks' draws and geometry), the cameras, the physics and the
dataset's format. Everything that writes a result records `BENCHMARK_VERSION`: a dataset's
`meta/info.json` (`fvla_benchmark_version`), an evaluation's `run.json`, and every table in
`results/` names the version it ran on. Results of different versions are not comparable.

| version | what | reproduced by |
|---|---|---|
| 1 | the first benchmark: 96 px cameras over the whole workspace, demonstrations that always arrive on target | commit `V1_COMMIT` of this repository (`git checkout a89885d`) |
| 2 | corrective demonstrations, no initial penetration, draw-order-independent images, cameras framing each task's targets, privileged `observation.environment_state`, flat LeRobot-editable features, s_hat labelled to each subtask's completing frame | this code |
"""

from __future__ import annotations

BENCHMARK_VERSION = 2
"""The version this code builds and records."""

V1_COMMIT = "a89885df7bed0b2ff01affd086f8c79f42bae0d0"
"""The last commit of benchmark v1: `git checkout` it to reproduce any v1 table or dataset."""
