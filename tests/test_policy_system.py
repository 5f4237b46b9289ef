"""PolicySystem alone: a tiny untrained policy on fixed observations, and the eval command."""

import json

import numpy as np
import pytest
import torch
from pydrake.systems.analysis import Simulator
from pydrake.systems.sensors import ImageRgba8U

from fvla_drake.eval import main as eval_main
from fvla_drake.policy import build_policy
from fvla_drake.policy.configuration import tiny_config
from fvla_drake.systems.policy_system import PolicyExecutionConfig, PolicySystem

PROMPT = "press the bottle down and hold it"
POSE0 = np.array([0.55, 0.0, 0.25, 0.0, 0.0, 1.0, 0.0])


def _system(variant="forcevla2", **execution):
    torch.manual_seed(0)
    policy = build_policy(tiny_config(variant), prompts=[PROMPT, "move above the bottle cap"])
    policy.eval()
    sys_ = PolicySystem(policy, PROMPT, POSE0, 0.0, PolicyExecutionConfig(**execution))
    ctx = sys_.CreateDefaultContext()
    rng = np.random.default_rng(0)
    for cam in ("left", "right", "wrist"):
        img = ImageRgba8U(96, 96)
        img.mutable_data[:] = rng.integers(0, 255, (96, 96, 4), dtype=np.uint8)
        sys_.GetInputPort(f"camera_{cam}").FixValue(ctx, img)
    sys_.GetInputPort("ee_pose").FixValue(ctx, POSE0)
    sys_.GetInputPort("contact_wrench").FixValue(ctx, np.array([0.0, 0.0, -3.0, 0.0, 0.0, 0.0]))
    sys_.GetInputPort("gripper_opening").FixValue(ctx, [0.0])
    sys_.GetInputPort("force_prompt").FixValue(ctx, "move above the bottle cap")
    return sys_, ctx


def _run(sys_, ctx, t):
    sim = Simulator(sys_, ctx)
    sim.AdvanceTo(t)
    return sim.get_context()


def test_replans_every_k_steps_and_outputs_finite_absolute_targets():
    sys_, ctx = _system(replan_every=5)
    ctx = _run(sys_, ctx, 1.05)                         # 11 action steps (0.001 s ... 1.001 s)
    mem = ctx.get_abstract_state(0).get_value()
    assert mem.step == 11 and mem.inferences == 3      # at steps 0, 5, 10
    action = sys_.GetOutputPort("action").Eval(ctx)
    assert np.all(np.isfinite(action)) and action.shape == (14,)
    assert abs(np.linalg.norm(action[3:7]) - 1.0) < 1e-9
    assert 0.0 <= action[13] <= 0.095
    s = sys_.GetOutputPort("transition").Eval(ctx)[0]
    assert 0.0 <= s <= 1.0
    gates = sys_.GetOutputPort("gates").Eval(ctx)
    assert np.all(np.isfinite(gates)) and np.all((gates >= 0) & (gates <= 1))   # top-1 routing: sum <= 1
    groups = np.asarray(sys_.GetOutputPort("group_gates").Eval(ctx)).reshape(4, 3)   # tokens x experts
    assert np.all(np.isfinite(groups)) and np.all((groups >= 0) & (groups <= 1))
    # top-1: each group's token-mean weights sum to at most 1; the visual and text tokens of E
    # make up `gates`' visual share with E'_state (2 tokens) and E_F (1)
    assert np.all(groups.sum(1) <= 1 + 1e-6)


def test_group_gates_are_nan_for_a_group_the_model_lacks():
    sys_, ctx = _system("moe_vm")                   # E_cond = [E; E'_state]: no E_F token
    ctx = _run(sys_, ctx, 0.15)
    groups = np.asarray(sys_.GetOutputPort("group_gates").Eval(ctx)).reshape(4, 3)
    assert np.all(np.isnan(groups[3])) and np.all(np.isfinite(groups[:3]))


def test_same_seed_same_actions_and_another_seed_differs():
    a = _system(seed=3)
    b = _system(seed=3)
    c = _system(seed=4)
    out = [sys_.GetOutputPort("action").Eval(_run(sys_, ctx, 0.35)) for sys_, ctx in (a, b, c)]
    np.testing.assert_array_equal(out[0], out[1])
    assert not np.allclose(out[0], out[2])


def test_position_only_variants_never_command_a_force():
    sys_, ctx = _system("pi0")
    ctx = _run(sys_, ctx, 0.55)
    np.testing.assert_array_equal(sys_.GetOutputPort("action").Eval(ctx)[7:13], 0.0)
    assert np.all(np.isnan(sys_.GetOutputPort("gates").Eval(ctx)))


def test_temporal_ensembling_replans_every_step():
    sys_, ctx = _system(temporal_ensemble=True)
    ctx = _run(sys_, ctx, 0.45)
    assert ctx.get_abstract_state(0).get_value().inferences == 5


def test_bad_execution_config_is_rejected():
    with pytest.raises(ValueError, match="replan_every"):
        _system(replan_every=0)


def test_eval_of_the_scripted_expert_writes_the_paper_table(tmp_path, capsys):
    assert eval_main(["--policy", "expert", "--tasks", "press_bottle", "--trials", "1", "--workers", "1",
                      "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    row = summary["per_task"]["press_bottle"]
    assert row["trials"] == 1 and row["successes"] == 1 and row["success_rate"] == 1.0
    assert summary["average_success_rate"] == 1.0
    assert "| Press bottle | Avg. |" in (tmp_path / "table.md").read_text()
    lines = (tmp_path / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 1 and json.loads(lines[0])["seed"] == 1_000_000
    # resuming with another policy would mix two policies' trials in one table: refused
    with pytest.raises(SystemExit) as e:
        eval_main(["--policy", "expert_position_only", "--tasks", "press_bottle", "--trials", "2",
                   "--workers", "1", "--out", str(tmp_path), "--resume"])
    assert e.value.code == 2 and "other settings" in capsys.readouterr().err
    assert len((tmp_path / "episodes.jsonl").read_text().splitlines()) == 1


@pytest.mark.parametrize("argv,message", [
    (["--policy", "expert", "--tasks", "fold_laundry"], "unknown task"),
    (["--policy", "expert", "--tasks", "press_bottle", "--perturb", "vase_rotate"], "no perturbation"),
    (["--policy", "/nonexistent/ckpt", "--tasks", "press_bottle"], "no checkpoint"),
    (["--policy", "/nonexistent/ckpt", "--seed-start", "5"], "overlaps the dataset"),
])
def test_eval_rejects_bad_arguments(tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as e:
        eval_main(argv + ["--out", str(tmp_path)])
    assert e.value.code == 2
    assert message in capsys.readouterr().err


def test_transition_is_evaluated_every_step_between_chunks():
    sys_, ctx = _system(replan_every=5)
    ctx = _run(sys_, ctx, 1.05)
    mem = ctx.get_abstract_state(0).get_value()
    assert mem.inferences == 3 and mem.head_evaluations == 8      # the other 8 of 11 steps
    off, ctx_off = _system(replan_every=5, transition_every_step=False)
    assert _run(off, ctx_off, 1.05).get_abstract_state(0).get_value().head_evaluations == 0
    # the light path gives the chunk's own s_t and gates for the same observation
    policy = sys_._policy
    batch, _ = sys_._batch(ctx, mem)
    full = policy.predict_action_chunk(batch, generator=torch.Generator().manual_seed(0))
    light = policy.predict_transition(batch)
    torch.testing.assert_close(light["transition"], full["transition"])
    for k in ("visual", "state", "force"):
        torch.testing.assert_close(light["gates"][k], full["gates"][k])


def test_a_new_force_prompt_starts_a_new_chunk_at_once():
    sys_, ctx = _system(replan_every=5)
    sim = Simulator(sys_, ctx)
    sim.AdvanceTo(0.25)                                   # steps 0, 1, 2: one chunk
    mem = sim.get_context().get_abstract_state(0).get_value()
    assert mem.inferences == 1
    sys_.GetInputPort("force_prompt").FixValue(sim.get_mutable_context(), PROMPT)
    sim.AdvanceTo(0.35)                                   # step 3 sees the new prompt
    mem = sim.get_context().get_abstract_state(0).get_value()
    assert mem.inferences == 2 and mem.chunk_prompt == PROMPT
    sim.AdvanceTo(0.75)                                   # steps 4-7: the schedule restarts from step 3
    assert sim.get_context().get_abstract_state(0).get_value().inferences == 2
    sim.AdvanceTo(0.85)                                   # step 8 = 3 + 5
    assert sim.get_context().get_abstract_state(0).get_value().inferences == 3


def test_prompt_time_counts_action_steps_since_the_prompt_changed():
    sys_, ctx = _system(replan_every=5)
    sim = Simulator(sys_, ctx)
    sim.AdvanceTo(0.25)                                   # steps 0, 1, 2 under the first prompt
    mem = sim.get_context().get_abstract_state(0).get_value()
    batch, _ = sys_._batch(sim.get_context(), mem)
    np.testing.assert_allclose(batch["observation.prompt_time"].numpy(), [0.3], rtol=1e-6)
    sys_.GetInputPort("force_prompt").FixValue(sim.get_mutable_context(), PROMPT)
    sim.AdvanceTo(0.55)                                   # steps 3, 4, 5 under the new one
    mem = sim.get_context().get_abstract_state(0).get_value()
    assert mem.prompt == PROMPT and mem.prompt_since_step == 3
    batch, _ = sys_._batch(sim.get_context(), mem)        # what step 6 will see
    np.testing.assert_allclose(batch["observation.prompt_time"].numpy(), [0.3], rtol=1e-6)


def test_position_only_variants_skip_the_per_step_heads():
    sys_, ctx = _system("pi0", replan_every=5)
    mem = _run(sys_, ctx, 1.05).get_abstract_state(0).get_value()
    assert mem.inferences == 3 and mem.head_evaluations == 0


def test_transition_threshold_is_validated_and_reaches_the_supervisor(tmp_path):
    with pytest.raises(ValueError, match="transition_threshold"):
        _system(transition_threshold=1.5)
    from fvla_drake.policy_runtime import LoadedPolicy
    from fvla_drake.tasks.runner import run_episode
    torch.manual_seed(0)
    policy = build_policy(tiny_config("forcevla2"), prompts=[PROMPT]).eval()
    loaded = LoadedPolicy("tiny", tmp_path, policy, PolicyExecutionConfig(transition_threshold=0.55))
    seen = []
    run_episode("press_bottle", 1_000_000, policy=loaded, time_limit_s=0.2,
                on_step=lambda t, parts: seen.append(parts["supervisor"]._threshold))
    assert seen and set(seen) == {0.55}


@pytest.mark.parametrize("variant, counted", [("forcevla2", True), ("pi0", False)])
def test_subtasks_are_counted_only_for_policies_that_drive_the_supervisor(tmp_path, variant, counted):
    from fvla_drake.policy_runtime import LoadedPolicy
    from fvla_drake.tasks.runner import run_episode
    torch.manual_seed(0)
    policy = build_policy(tiny_config(variant), prompts=[PROMPT]).eval()
    r = run_episode("press_bottle", 1_000_000, policy=LoadedPolicy("tiny", tmp_path, policy), time_limit_s=0.2)
    assert (r.summary["subtasks_completed"] == 0) if counted else (r.summary["subtasks_completed"] is None)


def test_every_variant_runs_closed_loop_without_the_privileged_environment_state(tmp_path):
    """Issue 25 item 5: observation.environment_state is a dataset label, never a policy input.
    Every variant runs a short closed-loop trial (as `eval` runs it): no EnvironmentState system in
    the diagram, no policy port that could read one, and actions from the policy's own
    observations. Where the labels are recorded (the demonstrator's recorded trial), the system
    feeds the recorder alone."""
    from fvla_drake.policy.configuration import VARIANTS
    from fvla_drake.policy_runtime import LoadedPolicy
    from fvla_drake.tasks.runner import make_episode_sim, simulate_episode
    for variant in VARIANTS:
        torch.manual_seed(0)
        policy = build_policy(tiny_config(variant), prompts=[PROMPT, "move above the bottle cap"]).eval()
        sim = make_episode_sim("press_bottle", 1_000_000, policy=LoadedPolicy("tiny", tmp_path, policy),
                               time_limit_s=0.15)
        assert not sim.diagram.HasSubsystemNamed("environment_state"), variant
        assert not any("environment" in sim.agent.get_input_port(i).get_name()
                       for i in range(sim.agent.num_input_ports())), variant
        simulate_episode(sim)
        action = sim.agent.GetOutputPort("action").Eval(sim.agent.GetMyContextFromRoot(sim.context))
        assert np.all(np.isfinite(action)), variant
    sim = make_episode_sim("press_bottle", 1_000_000, record=True, time_limit_s=0.15)
    env = sim.diagram.GetSubsystemByName("environment_state")
    readers = [(s.get_name(), i) for (s, i), (src, _) in sim.diagram.connection_map().items() if src is env]
    assert readers == [("recorder", sim.recorder.GetInputPort("environment_state").get_index())]
    assert len(simulate_episode(sim).frames[-1]["environment_state"]) == 6
