"""ActionNoise alone: a tiny diagram of a held action source and the noise system."""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem

from fvla_drake.config import ActionNoiseConfig
from fvla_drake.systems.action_noise import ActionNoise

POSE0 = np.array([0.5, 0.0, 0.2, 0.0, 1.0, 0.0, 0.0])


class ScriptedAction(LeafSystem):
    """An absolute hybrid action as a function of time (the demonstrator's place)."""

    def __init__(self, fn):
        super().__init__()
        self._fn = fn
        self.DeclareVectorOutputPort("action", 14, lambda c, o: o.SetFromVector(fn(c.get_time())))


def action(p, force_z=0.0, gripper=0.078):
    return np.concatenate([p, POSE0[3:], [0, 0, force_z, 0, 0, 0], [gripper]])


def run(fn, config, duration=20.0, sample_dt=0.1, wrench=None):
    b = DiagramBuilder()
    src = b.AddSystem(ScriptedAction(fn))
    noise = b.AddSystem(ActionNoise(config))
    b.Connect(src.get_output_port(), noise.GetInputPort("action"))
    if wrench is not None:
        b.ExportInput(noise.GetInputPort("contact_wrench"), "wrench")
    diagram = b.Build()
    sim = Simulator(diagram)
    ctx = sim.get_mutable_context()
    if wrench is not None:
        diagram.get_input_port(0).FixValue(ctx, np.asarray(wrench, float))
    nctx, sctx = noise.GetMyContextFromRoot(ctx), src.GetMyContextFromRoot(ctx)
    rows = []
    for k in range(1, int(round(duration / sample_dt)) + 1):
        sim.AdvanceTo(k * sample_dt + 0.005)
        rows.append((np.array(noise.GetOutputPort("action").Eval(nctx)), np.array(src.get_output_port().Eval(sctx))))
    out = np.array([r[0] for r in rows])
    inp = np.array([r[1] for r in rows])
    return out, inp


def moving(t, speed=0.1, **kw):
    """A horizontal transfer back and forth along x at `speed` m/s."""
    x = 0.5 + 0.1 * np.sin(speed / 0.1 * t)
    return action([x, 0.0, 0.2], **kw)


CFG = ActionNoiseConfig(sigma_m=0.01, seed=3, mode="ou")
HELD = ActionNoiseConfig(sigma_m=0.012, seed=3)


def test_a_free_space_transfer_is_offset_horizontally_only():
    out, inp = run(moving, CFG)
    offset = out[:, :2] - inp[:, :2]
    assert np.all(out[:, 2:] == inp[:, 2:])                      # z, orientation, wrench, gripper untouched
    assert np.max(np.linalg.norm(offset, axis=1)) <= CFG.max_offset_m + 1e-12
    assert 0.5 * CFG.sigma_m < offset.std() < 1.5 * CFG.sigma_m  # stationary std of the OU process


def test_the_noise_is_a_function_of_its_seed():
    a, _ = run(moving, CFG, duration=5.0)
    b, _ = run(moving, CFG, duration=5.0)
    c, _ = run(moving, ActionNoiseConfig(sigma_m=0.01, seed=4, mode="ou"), duration=5.0)
    assert np.array_equal(a, b) and not np.allclose(a, c)


@pytest.mark.parametrize("config", [CFG, HELD], ids=["ou", "held"])
@pytest.mark.parametrize("case", ["holding_still", "force_controlled", "descending"])
def test_holds_contacts_and_descents_run_on_the_clean_command(case, config):
    # "descending": v1's noise leaves every vertical move clean; the held one the slow (guarded) ones
    speed = 0.05 if config.mode == "ou" else 0.03
    fn = {"holding_still": lambda t: action([0.5, 0.0, 0.2]),
          "force_controlled": lambda t: moving(t, force_z=-10.0),
          "descending": lambda t: action([0.5, 0.0, 0.3 - speed * t])}[case]
    out, inp = run(fn, config, duration=4.0)
    assert np.allclose(out, inp)


def test_the_offset_decays_once_the_transfer_stops():
    stop = 10.0
    out, inp = run(lambda t: moving(min(t, stop)), CFG, duration=stop + 1.0)
    offset = np.linalg.norm(out[:, :2] - inp[:, :2], axis=1)
    assert offset[: int(stop / 0.1)].max() > 0.005               # it was perturbed while moving
    assert offset[-1] < 2e-4                                     # and back on the clean command 1 s after


@pytest.mark.parametrize("config", [CFG, HELD], ids=["ou", "held"])
def test_a_gripper_change_stops_the_noise(config):
    out, inp = run(lambda t: moving(t, gripper=0.078 if int(t * 10) % 2 else 0.0), config, duration=4.0)
    assert np.allclose(out, inp)


def test_a_held_offset_is_constant_then_released_to_the_clean_command():
    out, inp = run(moving, HELD, duration=20.0)
    offset = out[:, :2] - inp[:, :2]
    norm = np.linalg.norm(offset, axis=1)
    assert np.all(out[:, 2:] == inp[:, 2:])
    lo, hi = HELD.hold_norm_range
    on = norm > 0
    assert on[1] or on[2]                                        # a transfer starts with a hold
    assert np.all((norm[on] >= lo * HELD.sigma_m - 1e-12) & (norm[on] <= hi * HELD.sigma_m + 1e-12))
    # piecewise constant: each run of non-zero samples holds one value, for at most the longest hold
    runs, start = [], None
    for k in range(len(norm) + 1):
        if k < len(norm) and on[k] and start is None:
            start = k
        elif (k == len(norm) or not on[k] or np.any(offset[k] != offset[start])) and start is not None:
            runs.append((start, k))
            start = k if k < len(norm) and on[k] else None
    assert len(runs) >= 3 and 0.3 < on.mean() < 0.9
    for a, b in runs:
        assert np.all(offset[a:b] == offset[a])
        assert (b - a) * 0.1 <= HELD.hold_duration_range_s[1] + 0.1 + 1e-9


def test_a_held_offset_is_released_at_once_when_the_transfer_stops():
    stop = 1.0                                                   # inside the first hold (>= 0.4 s)
    out, inp = run(lambda t: moving(min(t, stop)), HELD, duration=3.0)
    norm = np.linalg.norm(out[:, :2] - inp[:, :2], axis=1)
    assert norm[: int(stop / 0.1) - 2].max() > 0.005
    assert np.all(norm[int(stop / 0.1) + 1:] == 0.0)


def test_held_noise_is_a_function_of_its_seed():
    a, _ = run(moving, HELD, duration=6.0)
    b, _ = run(moving, HELD, duration=6.0)
    c, _ = run(moving, ActionNoiseConfig(sigma_m=0.012, seed=4), duration=6.0)
    assert np.array_equal(a, b) and not np.allclose(a, c)


def test_bad_settings_are_named():
    with pytest.raises(ValueError, match="ActionNoise"):
        ActionNoise(ActionNoiseConfig(sigma_m=-0.01))
    with pytest.raises(ValueError, match="time constants"):
        ActionNoise(ActionNoiseConfig(sigma_m=0.01, tau_s=0.0))
    with pytest.raises(ValueError, match="seed"):
        ActionNoise(ActionNoiseConfig(sigma_m=0.01, seed=-1))
    with pytest.raises(ValueError, match="mode must be one of held, ou"):
        ActionNoise(ActionNoiseConfig(sigma_m=0.01, mode="white"))
    with pytest.raises(ValueError, match="hold_duration_range_s"):
        ActionNoise(ActionNoiseConfig(sigma_m=0.01, hold_duration_range_s=(0.0, 1.0)))


# --- the share of corrective episodes (fvla_drake.data.generate) ------------------------------
def test_the_corrective_choice_is_a_function_of_the_seed_with_the_share_asked():
    from fvla_drake.data.generate import is_corrective
    seeds = range(500_000, 502_000)
    picks = [is_corrective(s, 0.5) for s in seeds]
    assert picks == [is_corrective(s, 0.5) for s in seeds]
    assert 0.45 < np.mean(picks) < 0.55
    assert not any(is_corrective(s, 0.0) for s in seeds) and all(is_corrective(s, 1.0) for s in seeds)


def test_an_episode_job_perturbs_only_its_share_and_says_so():
    from fvla_drake.data.generate import EpisodeJob, GenerationConfig, _noise_metadata, is_corrective
    job = EpisodeJob("/tmp/x", "assemble_gears", 4, 0, 2, 500_000, 5, 0.012, 0.5)
    for seed in range(500_000, 500_020):
        noise, meta = job.noise_for(seed), _noise_metadata(job, seed)
        assert (noise is not None) == is_corrective(seed, 0.5) == bool(meta["corrective"])
        assert meta["action_noise_m"] == (0.012 if noise is not None else 0.0)
        if noise is not None:
            assert noise.sigma_m == 0.012 and noise.seed == seed and noise.mode == "held"
    clean = EpisodeJob("/tmp/x", "assemble_gears", 4, 0, 2, 0, 5)
    assert clean.noise_for(3) is None and _noise_metadata(clean, 3) == {}
    everyone = EpisodeJob("/tmp/x", "assemble_gears", 4, 0, 2, 0, 5, 0.01)
    assert everyone.noise_for(3) is not None and _noise_metadata(everyone, 3) == {"action_noise_m": 0.01}
    assert "corrective_share" not in GenerationConfig(("press_bottle",), 2, 0).to_json()
    assert GenerationConfig(("press_bottle",), 2, 0, 0.012, 0.5).to_json()["corrective_share"] == 0.5


@pytest.mark.parametrize("argv, message", [
    (["--corrective-share", "0.5"], "--corrective-share needs --action-noise"),
    (["--action-noise", "0.01", "--corrective-share", "1.5"], r"--corrective-share must be a number in \[0, 1\]"),
])
def test_a_bad_corrective_share_is_named(argv, message, tmp_path, capsys):
    from fvla_drake.data.generate import main
    with pytest.raises(SystemExit) as exc:
        main(["--tasks", "press_bottle", "--episodes-per-task", "1", "--out", str(tmp_path / "d"), *argv])
    assert exc.value.code == 2
    import re
    assert re.search(message, capsys.readouterr().err)


def test_a_fast_descent_holds_an_offset_briefly_then_runs_clean():
    out, inp = run(lambda t: action([0.5, 0.0, 0.3 - 0.06 * t]), HELD, duration=4.0)
    norm = np.linalg.norm(out[:, :2] - inp[:, :2], axis=1)
    on = np.flatnonzero(norm > 0)
    assert len(on) > 0 and on[0] <= 2                             # the descent starts off its target
    assert len(on) * 0.1 <= HELD.descent_hold_max_s + 0.1 + 1e-9  # each hold at most descent_hold_max_s
    assert np.all(out[:, 2:] == inp[:, 2:])


@pytest.mark.parametrize("config", [HELD, CFG], ids=["held", "ou"])
def test_a_sensed_contact_force_releases_the_offset(config):
    """A position-controlled move through a medium (retrieve_plate's sand sweeps) is contact."""
    free, inp = run(moving, config, duration=8.0)
    assert np.abs(free[:, :2] - inp[:, :2]).max() > 1e-3
    light, _ = run(moving, config, duration=8.0, wrench=[0.0, 0.0, -0.5 * config.release_force_N, 0, 0, 0])
    np.testing.assert_array_equal(light, free)                 # below the threshold: unchanged
    pushed, inp = run(moving, config, duration=8.0, wrench=[0.0, 3.0 * config.release_force_N, 0.0, 0, 0, 0])
    assert np.abs(pushed[:, :2] - inp[:, :2]).max() < 1e-9     # touching all along: never offset


@pytest.mark.parametrize("config", [HELD, CFG], ids=["held", "ou"])
def test_the_demonstrator_can_forbid_the_noise(config):
    """The `perturbable` input: 1 changes nothing, 0 (a search through a medium) means no offset."""
    def run_flag(flag):
        b = DiagramBuilder()
        src = b.AddSystem(ScriptedAction(moving))
        noise = b.AddSystem(ActionNoise(config))
        b.Connect(src.get_output_port(), noise.GetInputPort("action"))
        b.ExportInput(noise.GetInputPort("perturbable"), "perturbable")
        diagram = b.Build()
        sim = Simulator(diagram)
        diagram.get_input_port(0).FixValue(sim.get_mutable_context(), [flag])
        nctx = noise.GetMyContextFromRoot(sim.get_context())
        out = []
        for k in range(1, 81):
            sim.AdvanceTo(0.1 * k + 0.005)
            out.append(np.array(noise.GetOutputPort("action").Eval(nctx)))
        return np.array(out)
    free, inp = run(moving, config, duration=8.0)
    assert np.abs(free[:, :2] - inp[:, :2]).max() > 1e-3
    np.testing.assert_array_equal(run_flag(1.0), free)
    np.testing.assert_array_equal(run_flag(0.0), inp)


def test_retrieve_plates_search_in_the_sand_is_not_perturbable():
    """Only the approach in the air may be perturbed: a held offset in the sand shifts a sweep
    lane past the plate (seed 900,001 failed that way, results/corrective_pilot)."""
    from fvla_drake.tasks import get_task
    from fvla_drake.tasks.retrieve_plate.expert import NominalGraspPlan, PlateSearchPlan

    task = get_task("retrieve_plate")
    params = task.sample(900001).params
    first = PlateSearchPlan(task, params).first_phase().steps
    assert first[0].perturbable and not any(s.perturbable for s in first[1:])
    nominal = NominalGraspPlan(task, params).steps()
    moves = [s for s in nominal[1:] if s.label not in ("open", "close")]      # gripper steps do not move
    assert nominal[0].perturbable and moves and not any(s.perturbable for s in moves)
