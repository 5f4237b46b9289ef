"""Per-call wall time of the station's Python leaf systems on a mid-episode context.

    PYTHONPATH=<code> python benchmarks/leaf_system_calls.py LABEL

Builds a recorded `clean_board` trial (seed 1), simulates 0.5 s, then times the F/T sensor's
sample, the controller's update, the set-point interpolator's update and a cached port read,
best of 5 x 600 calls, on copies of the update's state. Run it with PYTHONPATH=/work/v1 and
with this code, alternately, on the same machine: the ratios are the figures
(docs/performance.md, "The Python leaf systems"). Prints LABEL and a dict, in microseconds.
"""
import time, sys, numpy as np
from fvla_drake.tasks.runner import make_episode_sim
sim = make_episode_sim("clean_board", 1, record=True)
sim.simulator.AdvanceTo(0.5)
ctx = sim.context; st = sim.station
ft = st.ft_sensor; ctrl = st.controller
interp = sim.diagram.GetSubsystemByName("setpoints")
ftc, cc, ic = (s.GetMyContextFromRoot(ctx) for s in (ft, ctrl, interp))
def T(f, n=3000):
    f(); best = 1e9
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(n // 5): f()
        best = min(best, (time.perf_counter() - t0) / (n // 5) * 1e6)
    return round(best, 1)
ds, ds2, ds3 = ft.AllocateDiscreteVariables(), ctrl.AllocateDiscreteVariables(), interp.AllocateDiscreteVariables()
ds.SetFrom(ftc.get_discrete_state()); ds2.SetFrom(cc.get_discrete_state()); ds3.SetFrom(ic.get_discrete_state())
# the controller reads target_pose/target_wrench through the ports: time an update with them cached
r = {"ft_sample_us": T(lambda: ft._sample(ftc, ds)), "controller_update_us": T(lambda: ctrl._update(cc, ds2)),
     "interp_update_us": T(lambda: interp._interpolate(ic, ds3)),
     "target_wrench_port_eval_us": T(lambda: interp.GetOutputPort("target_wrench").Eval(ic))}
print(sys.argv[1], r, flush=True)
