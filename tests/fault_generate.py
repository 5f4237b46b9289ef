"""`python tests/fault_generate.py ARGS`: the generation CLI with the simulation replaced by a
fast synthetic recorder (tests/test_fault_injection.py).

Everything but the physics is the real command: the argument checks, the output lock, the spawn
worker pool, staging in the workers and the commit in the parent, interrupts, `--resume`,
`finalize` and the checksums. The replacement is installed at import, so the spawn workers (which
import this file as `__mp_main__`) run it too. A trial takes FAULT_SIM_S seconds (default 0.3,
the window in which faults land) and fails on seeds = 1 mod 4, so the retry path runs as well;
its episode is `make_synthetic_episode(task, seed)`, so the dataset is a function of the arguments.
"""

from __future__ import annotations

import os
import sys
import time
from types import SimpleNamespace

import numpy as np

import fvla_drake.data.generate as gen
import fvla_drake.tasks as tasks
import fvla_drake.tasks.runner as runner
from fvla_drake.data.synthetic import make_synthetic_episode

SIM_S = float(os.environ.get("FAULT_SIM_S", "0.3"))


def fake_run_episode(task_name, seed, policy=None, record=False, action_noise=None):
    time.sleep(SIM_S)
    ok = seed % 4 != 1
    return SimpleNamespace(summary={"seed": int(seed), "success": ok, "failure": None if ok else "synthetic",
                                    "sim_time_s": 1.0, "wall_time_s": SIM_S})


def fake_episode_from_recording(task, result, spec, seed, metadata):
    episode = make_synthetic_episode(task.name, seed=int(seed), length=12 + int(seed) % 5,
                                     image_shape=spec.image_shape, cameras=spec.cameras, fps=spec.fps)
    episode.metadata = {**metadata, "frames_trimmed": 0}
    # plain ramps, not the synthetic scene: libx264 encodes textured 96 x 96 frames into one of two
    # bitstreams now and then on a loaded machine (data/video.py), which is not what this tests
    T, (H, W) = episode.length, spec.image_shape
    for k, cam in enumerate(spec.cameras):
        ramp = (np.arange(T)[:, None, None] * 5 + np.arange(W)[None, None, :] + 7 * int(seed) + 11 * k) % 256
        episode.images[cam] = np.broadcast_to(ramp[..., None], (T, H, W, 3)).astype(np.uint8).copy()
    return episode


runner.run_episode = fake_run_episode
tasks.get_task = lambda name: SimpleNamespace(name=name, environment_state_names=())
gen.episode_from_recording = fake_episode_from_recording

if __name__ == "__main__":
    sys.exit(gen.main(sys.argv[1:]))
