"""Probe: which controller gain a 2 ms plant step cannot carry (results/physics_convergence/step_2ms/README.md).

    PYTHONPATH=. python results/physics_convergence/step_2ms/gain_probe.py
"""
import numpy as np, dataclasses
from fvla_drake.config import PlantConfig, StationConfig, ControllerConfig
from fvla_drake.tasks.runner import run_episode
base = ControllerConfig(rate_hz=500.0)
variants = {"as is": base, "kd_null 0": dataclasses.replace(base, kd_null=0.0),
            "kd_pose/2": dataclasses.replace(base, kd_pose=tuple(np.array(base.kd_pose) / 2)),
            "kd_pose rot/2": dataclasses.replace(base, kd_pose=tuple(np.array(base.kd_pose) * [1, 1, 1, .5, .5, .5]))}
for name, cc in variants.items():
    vmax = []
    def watch(t, d):
        st = d["station_system"]; c = st.GetMyContextFromRoot(d["context"])
        vmax.append(round(float(np.abs(st.GetOutputPort("robot_state").Eval(c)[7:]).max()), 2))
    r = run_episode("press_bottle", 0, station_config=StationConfig(plant=PlantConfig(time_step=2e-3), controller=cc), on_step=watch, time_limit_s=0.6)
    print(name, r.summary["failure"], vmax, flush=True)
