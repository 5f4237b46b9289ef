"""The policy network: shapes, gradients, absent inputs, sampler, normalisation, over-fitting.

Every test uses `tiny_config` (32 px views, width 32, one layer each) and 1 thread.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from fvla_drake.config import FORCE_SCALE, GRIPPER_MAX_OPENING_M
from fvla_drake.policy.configuration import VARIANTS, tiny_config
from fvla_drake.policy.layers import AdaptiveNorm
from fvla_drake.policy.modeling import ForceVLA2Policy, build_policy
from fvla_drake.policy.normalize import compute_stats
from fvla_drake.policy.testing import SYNTHETIC_PROMPTS, synthetic_batch

ALL_VARIANTS = sorted(VARIANTS)
FORCE_MODULES = ("phi_F", "vlm_force_in", "vlm_force_pos", "limoe", "moe", "transition_head")
"""Top-level modules of FlowMatchingVLA that carry force (or force-prompt) information."""


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="normalisation statistics have no")
        yield
    torch.set_num_threads(threads)


def make_policy(variant: str, seed: int = 0, stats=None, **overrides) -> tuple[ForceVLA2Policy, dict]:
    torch.manual_seed(seed)
    cfg = tiny_config(variant, **overrides)
    policy = build_policy(cfg, list(SYNTHETIC_PROMPTS), stats=stats)
    batch = synthetic_batch(cfg, 2, torch.Generator().manual_seed(seed))
    return policy, batch


def open_gates(policy: ForceVLA2Policy) -> None:
    """Give pi0.5's zero-initialised adaptive-norm modulations random weights: at
    initialisation (adaLN-Zero) its action expert ignores the conditioning on purpose."""
    with torch.no_grad():
        for module in policy.modules():
            if isinstance(module, AdaptiveNorm):
                module.modulation.weight.normal_(0.0, 0.2)
                module.modulation.bias.normal_(0.0, 0.2)


def fixed_noise(policy: ForceVLA2Policy, batch_size: int, seed: int = 1) -> torch.Tensor:
    cfg = policy.config
    return torch.randn(batch_size, cfg.chunk_size, cfg.model_action_dim, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("variant", ALL_VARIANTS)
def test_shapes(variant):
    policy, batch = make_policy(variant)
    cfg = policy.config
    loss, info = policy(batch)
    assert loss.ndim == 0 and torch.isfinite(loss)
    assert all(isinstance(v, float) and np.isfinite(v) for v in info.values())
    assert info["loss"] == pytest.approx(loss.item())
    out = policy.eval().predict_action_chunk(batch)
    assert out["action"].shape == (2, 30, 14)
    assert out["transition"].shape == (2,)
    assert ((out["transition"] >= 0) & (out["transition"] <= 1)).all()
    assert set(out["gates"]) == {"visual", "state", "force"}
    assert all(g.shape == (2,) for g in out["gates"].values())
    if cfg.cross_moe:
        total = sum(out["gates"].values())
        assert torch.all(total <= 1 + 1e-5) and torch.all(total > 0)
        assert "gate_force" in info
    else:
        assert all(torch.isnan(g).all() for g in out["gates"].values())
    if cfg.action_space != "hybrid":
        assert torch.all(out["action"][..., 7:13] == 0), "position-only policies must return f = 0"
    else:
        assert torch.any(out["action"][..., 7:13] != 0)
    if cfg.action_space == "acp":
        assert out["acp"].shape == (2, 30, 12)
        assert torch.all((out["acp"][..., 10] >= cfg.acp_k_min) & (out["acp"][..., 10] <= cfg.acp_k_max))
    if not cfg.predict_transition:
        assert torch.all(out["transition"] == 0) and "transition_loss" not in info


@pytest.mark.parametrize("variant", ALL_VARIANTS)
def test_gradients_reach_every_module(variant):
    policy, batch = make_policy(variant)
    # One optimiser step first: pi0.5's adaLN-Zero gates start closed, which blocks the
    # gradient of its residual branches at initialisation only.
    opt = torch.optim.Adam(policy.parameters(), lr=1e-2)
    policy(batch)[0].backward()
    opt.step()
    opt.zero_grad(set_to_none=True)
    policy(batch)[0].backward()
    no_grad = [n for n, p in policy.named_parameters() if p.grad is None]
    assert not no_grad, f"parameters outside the graph: {no_grad}"
    zero = [n for n, p in policy.named_parameters() if not torch.any(p.grad != 0)]
    # A sparse router may leave an expert without tokens in a batch of two; everything else
    # must learn.
    zero = [n for n in zero if ".experts." not in n]
    assert not zero, f"parameters with zero gradient: {zero}"
    assert all(torch.isfinite(p.grad).all() for p in policy.parameters())
    top = {name for name, _ in policy.model.named_children()}
    if not policy.config.uses_force and not policy.config.use_force_prompt:
        assert not top & set(FORCE_MODULES), f"{variant} has force modules {top & set(FORCE_MODULES)}"
    if variant == "pi0":
        assert policy.model.state_in.in_features == 8
        assert not any("force" in n or "phi_F" in n for n, _ in policy.named_parameters())


def test_every_moe_expert_learns_with_dense_gating():
    policy, batch = make_policy("forcevla2", moe_gating="softmax")
    policy(batch)[0].backward()
    for name, p in policy.model.moe.named_parameters():
        assert torch.any(p.grad != 0), name


MOE_VARIANTS = [v for v in VARIANTS if tiny_config(v).cross_moe]
ROUTER_GRADIENT_FRACTION = 0.03
"""The router's gradient norm over the experts', from the task loss alone on a batch of 8: ~1e-5
when a norm after the MoE cancels a top-1 weight (the "normed" output), 0.1-0.4 with eq. 6 as
written (dense gating: 0.17-0.54)."""


def _router_gradient_fraction(policy, batch) -> float:
    policy(batch)[0].backward()
    moe = policy.model.moe
    gate = torch.cat([p.grad.flatten() for p in moe.gate.parameters()]).norm()
    experts = torch.cat([p.grad.flatten() for p in moe.experts.parameters()]).norm()
    return float(gate / experts)


@pytest.mark.parametrize("gating", ["topk", "softmax"])
@pytest.mark.parametrize("variant", MOE_VARIANTS)
def test_the_task_loss_trains_the_router(variant, gating):
    """With the balance term off, the router learns from the flow loss (eq. 6 as written)."""
    policy, _ = make_policy(variant, moe_gating=gating, moe_aux_loss_weight=0.0)
    batch = synthetic_batch(policy.config, 8, torch.Generator().manual_seed(0))
    assert policy.config.moe_output == "weighted_sum"
    assert _router_gradient_fraction(policy, batch) > ROUTER_GRADIENT_FRACTION


def test_the_phase_gate_lets_every_token_see_the_wrench():
    policy, batch = make_policy("forcevla2", moe_phase_gate=True)
    with torch.no_grad():
        for p in policy.model.moe.phase_gate.parameters():      # zero-initialised: open it
            p.normal_(0.0, 1.0)
    policy.eval()
    pushed = dict(batch, **{"observation.force": batch["observation.force"] + 40.0})
    with torch.no_grad():
        a = policy.predict_transition(batch)["group_gates"]["visual"]
        b = policy.predict_transition(pushed)["group_gates"]["visual"]
    assert not torch.allclose(a, b)           # the image tokens' routing moves with the force
    plain, _ = make_policy("forcevla2")
    with torch.no_grad():
        a = plain.eval().predict_transition(batch)["group_gates"]["visual"]
        b = plain.predict_transition(pushed)["group_gates"]["visual"]
    torch.testing.assert_close(a, b, rtol=0, atol=0)   # without it they cannot see it


def test_the_normed_moe_output_of_older_checkpoints_starves_the_top1_router():
    policy, _ = make_policy("forcevla2", moe_output="normed", moe_aux_loss_weight=0.0)
    batch = synthetic_batch(policy.config, 8, torch.Generator().manual_seed(0))
    assert _router_gradient_fraction(policy, batch) < 1e-3


def test_checkpoint_from_before_moe_output_loads_as_trained(tmp_path):
    import json

    from fvla_drake.policy import load_pretrained

    policy, batch = make_policy("forcevla2", moe_output="normed")
    policy.eval().save_pretrained(tmp_path / "old")
    doc = json.loads((tmp_path / "old/config.json").read_text())
    del doc["config"]["moe_output"]
    (tmp_path / "old/config.json").write_text(json.dumps(doc))
    old = load_pretrained(tmp_path / "old")
    assert old.config.moe_output == "normed"
    with torch.no_grad():
        a = policy.predict_transition(batch)["transition"]
        b = old.predict_transition(batch)["transition"]
    torch.testing.assert_close(a, b, rtol=0, atol=0)


def _perturbed(batch: dict, key: str) -> dict:
    out = dict(batch)
    if key == "force":
        out["observation.force"] = batch["observation.force"] + 20.0
        out["observation.force_history"] = batch["observation.force_history"] - 20.0
    elif key == "force_prompt":
        out["force_prompt"] = list(reversed(batch["force_prompt"]))
        out["force_prompt"][0] = "wipe the board clicks"
    elif key == "state":
        out["observation.state"] = batch["observation.state"] + 0.5
    elif key == "prompt_time":
        out["observation.prompt_time"] = batch["observation.prompt_time"] * 0.1 + 0.2
    return out


@pytest.mark.parametrize("variant", ALL_VARIANTS)
def test_absent_inputs_are_absent(variant):
    policy, batch = make_policy(variant)
    open_gates(policy)
    policy.eval()
    cfg = policy.config
    noise = fixed_noise(policy, 2)

    def predict(b):
        return policy.predict_action_chunk(b, noise=noise)

    ref = predict(batch)
    uses = {"force": cfg.uses_force, "force_prompt": cfg.use_force_prompt, "state": True,
            "prompt_time": cfg.prompt_time_input}
    for key, used in uses.items():
        out = predict(_perturbed(batch, key))
        same = torch.equal(out["action"], ref["action"]) and torch.equal(out["transition"], ref["transition"])
        assert same != used, f"{variant}: output {'ignores' if used else 'depends on'} {key}"
    if not cfg.uses_force:
        stripped = {k: v for k, v in batch.items() if k not in ("observation.force", "observation.force_history")}
        assert torch.equal(predict(stripped)["action"], ref["action"])
    if not cfg.use_force_prompt:
        assert torch.equal(predict({k: v for k, v in batch.items() if k != "force_prompt"})["action"], ref["action"])
    if not cfg.prompt_time_input:
        assert torch.equal(predict({k: v for k, v in batch.items() if k != "observation.prompt_time"})["action"],
                           ref["action"])
    else:
        with pytest.raises(KeyError, match="observation.prompt_time"):
            predict({k: v for k, v in batch.items() if k != "observation.prompt_time"})


def test_prompt_time_features_and_variants():
    from fvla_drake.policy.configuration import VARIANTS, make_config

    for name in VARIANTS:
        cfg = make_config(name)
        # every variant that reads the force prompt also reads how long it has been on
        assert cfg.prompt_time_input == cfg.use_force_prompt, name
    policy, batch = make_policy("forcevla2")
    feats = policy.processor.prompt_time_features(torch.tensor([0.0, 2.0, 4.0, 10.0, 30.0]))
    torch.testing.assert_close(feats, torch.tensor([[-1.0, -1.0], [0.0, -0.8], [1.0, -0.6], [1.0, 0.0], [1.0, 1.0]]))
    for bad in (-0.1, float("nan")):
        with pytest.raises(ValueError, match="prompt_time"):
            policy.processor.prompt_time_features(torch.tensor([bad]))
    with pytest.raises(ValueError, match=r"must be \[B\]"):
        policy.predict_action_chunk({**batch, "observation.prompt_time": batch["observation.prompt_time"][:, None]})


def test_config_without_prompt_time_loads_as_trained():
    """A config.json written before prompt_time_input existed describes a model without it."""
    from fvla_drake.policy.configuration import PolicyConfig, make_config

    d = make_config("forcevla2").to_dict()
    del d["prompt_time_input"], d["prompt_time_scales_s"]
    old = PolicyConfig.from_dict(d)
    assert not old.prompt_time_input and old.state_input_dim == old.state_dim
    with pytest.raises(ValueError, match="prompt_time_input needs use_force_prompt"):
        make_config("pi0", prompt_time_input=True)


def test_checkpoint_from_before_prompt_time_loads_and_runs(tmp_path):
    import json

    from fvla_drake.policy import load_pretrained

    policy, batch = make_policy("forcevla2", prompt_time_input=False, transition_head_input="pooled")
    policy.save_pretrained(tmp_path / "old")
    doc = json.loads((tmp_path / "old/config.json").read_text())
    del doc["config"]["prompt_time_input"], doc["config"]["prompt_time_scales_s"], doc["config"]["transition_head_input"]
    (tmp_path / "old/config.json").write_text(json.dumps(doc))
    old = load_pretrained(tmp_path / "old")
    assert not old.config.prompt_time_input and old.config.transition_head_input == "pooled"
    del batch["observation.prompt_time"]
    assert torch.isfinite(old.predict_transition(batch)["transition"]).all()
    # written now, the same config contradicts the variant table: refused
    policy.save_pretrained(tmp_path / "new")
    with pytest.raises(ValueError, match="prompt_time_input=False"):
        load_pretrained(tmp_path / "new")


@pytest.mark.parametrize("variant", ["forcevla2", "forcevla", "pi05"])
def test_samples_are_independent_of_batch_mates(variant):
    policy, batch = make_policy(variant)
    open_gates(policy)
    policy.eval()
    noise = fixed_noise(policy, 2)
    both = policy.predict_action_chunk(batch, noise=noise)["action"]
    first = {k: (v[:1] if isinstance(v, torch.Tensor) else v[:1]) for k, v in batch.items()}
    alone = policy.predict_action_chunk(first, noise=noise[:1])["action"]
    torch.testing.assert_close(both[:1], alone, rtol=1e-5, atol=1e-6)


def test_sampler():
    policy, batch = make_policy("forcevla2")
    policy.eval()
    policy.traced_inference = False      # the calls of the algorithm itself (tracing calls them once more)
    calls = {"encode": 0, "velocity": 0}
    encode, velocity = policy.model.encode, policy.model.velocity

    def counted(name, fn):
        def wrapper(*args, **kwargs):
            calls[name] += 1
            return fn(*args, **kwargs)

        return wrapper

    policy.model.encode = counted("encode", encode)
    policy.model.velocity = counted("velocity", velocity)
    out = policy.predict_action_chunk(batch, generator=torch.Generator().manual_seed(3))
    assert calls == {"encode": 1, "velocity": policy.config.num_inference_steps}, "conditioning once, 10 steps"
    action = out["action"]
    assert action.shape == (2, 30, 14) and torch.isfinite(action).all()
    torch.testing.assert_close(action[..., 3:7].norm(dim=-1), torch.ones(2, 30))
    assert torch.all(action[..., 3] >= 0)
    assert torch.all((action[..., 13] >= 0) & (action[..., 13] <= GRIPPER_MAX_OPENING_M))
    again = policy.predict_action_chunk(batch, generator=torch.Generator().manual_seed(3))["action"]
    other = policy.predict_action_chunk(batch, generator=torch.Generator().manual_seed(4))["action"]
    assert torch.equal(action, again) and not torch.equal(action, other)


def test_euler_integration_matches_constant_velocity():
    # With a constant velocity v the sampler must return noise - v (t from 1 to 0).
    policy, batch = make_policy("pi0")
    policy.eval()
    v = 0.3 * torch.ones(2, 30, policy.config.model_action_dim)
    policy.model.velocity = lambda x, t, cond: v
    noise = fixed_noise(policy, 2)
    out = policy.predict_action_chunk(batch, noise=noise)
    expected = policy.processor.postprocess_actions(noise - v)["action"]
    torch.testing.assert_close(out["action"], expected)


def test_flow_time_distribution():
    policy, _ = make_policy("pi0")
    t = policy.sample_time(20000, generator=torch.Generator().manual_seed(0))
    cfg = policy.config
    assert t.min() >= cfg.time_offset and t.max() <= cfg.time_offset + cfg.time_scale
    mean = cfg.time_beta_alpha / (cfg.time_beta_alpha + cfg.time_beta_beta)  # Beta(1.5, 1): 0.6
    assert float(t.mean()) == pytest.approx(mean * cfg.time_scale + cfg.time_offset, abs=0.01)


def test_flow_loss_convention():
    # x_t = t noise + (1 - t) a, u = noise - a: a velocity predicting u exactly gives zero loss.
    policy, batch = make_policy("pi0")
    target, _ = policy.processor.prepare_targets(batch)
    noise, time = torch.randn_like(target), torch.full((2,), 0.7)
    seen = {}

    def oracle(x_t, t, cond):
        seen["x_t"] = x_t
        return noise - target

    policy.model.velocity = oracle
    loss, info = policy(batch, noise=noise, time=time)
    torch.testing.assert_close(seen["x_t"], 0.7 * noise + 0.3 * target)
    assert info["flow_loss"] == pytest.approx(0.0, abs=1e-10)


def test_normalisation():
    cfg = tiny_config("forcevla2")
    gen = torch.Generator().manual_seed(0)
    data = [synthetic_batch(cfg, 8, gen) for _ in range(4)]
    arrays = {k: torch.cat([d[k] for d in data]).numpy() for k in ("observation.state", "observation.force", "action")}
    stats = compute_stats(arrays)
    policy = build_policy(cfg, list(SYNTHETIC_PROMPTS), stats=stats)
    proc = policy.processor
    batch = data[0]
    # force: FORCE_SCALE by default ("scale"), state and action: z-score of the statistics
    inputs = proc.prepare_inputs(batch)
    torch.testing.assert_close(inputs.force, batch["observation.force"] / torch.tensor(FORCE_SCALE))
    mean = torch.tensor(stats["observation.state"]["mean"], dtype=torch.float32)
    std = torch.tensor(stats["observation.state"]["std"], dtype=torch.float32)
    torch.testing.assert_close(inputs.state[:, :8], (batch["observation.state"] - mean) / std)
    torch.testing.assert_close(inputs.state[:, 8:], proc.prompt_time_features(batch["observation.prompt_time"]))
    target, valid = proc.prepare_targets(batch)
    assert valid.all()
    back = proc.postprocess_actions(target)["action"]
    torch.testing.assert_close(back[..., 0:3], batch["action"][..., 0:3], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(back[..., 7:14], batch["action"][..., 7:14], rtol=1e-5, atol=1e-5)
    # no statistics: the wrench in the action is scaled by FORCE_SCALE, the rest untouched
    bare = build_policy(cfg, list(SYNTHETIC_PROMPTS)).processor
    t_bare, _ = bare.prepare_targets(batch)
    torch.testing.assert_close(t_bare[..., 7:13], batch["action"][..., 7:13] / torch.tensor(FORCE_SCALE))
    torch.testing.assert_close(t_bare[..., 0:7], batch["action"][..., 0:7])
    # pi0.5: quantile normalisation, state written as bin tokens into the prompt
    pi05 = build_policy(tiny_config("pi05"), list(SYNTHETIC_PROMPTS), stats=stats).processor
    inputs = pi05.prepare_inputs(batch)
    bins = inputs.tokens[:, :][inputs.tokens >= pi05._bin0].view(8, 8) - pi05._bin0
    lo = torch.tensor(stats["observation.state"]["q01"], dtype=torch.float32)
    hi = torch.tensor(stats["observation.state"]["q99"], dtype=torch.float32)
    x = ((batch["observation.state"] - lo) / (hi - lo) * 2 - 1).clamp(-1, 1)
    expected = torch.floor((x + 1) * 128).clamp(0, 255).long()
    assert torch.equal(bins, expected)


def test_missing_inputs_fail_clearly():
    policy, batch = make_policy("acp")
    with pytest.raises(KeyError, match="observation.force_history"):
        policy({k: v for k, v in batch.items() if k != "observation.force_history"})
    policy, batch = make_policy("forcevla2")
    with pytest.raises(KeyError, match="transition"):
        policy({k: v for k, v in batch.items() if k != "transition"})
    with pytest.raises(ValueError, match="observation.state"):
        policy({**batch, "observation.state": batch["observation.state"][:, :7]})


def test_images_of_other_sizes_and_dtypes():
    policy, batch = make_policy("pi0")
    policy.eval()
    noise = fixed_noise(policy, 2)
    ref = policy.predict_action_chunk(batch, noise=noise)["action"]
    as_float = {k: (v.float() / 255.0 if k.startswith("observation.images") else v) for k, v in batch.items()}
    torch.testing.assert_close(policy.predict_action_chunk(as_float, noise=noise)["action"], ref)
    bigger = {
        k: (torch.nn.functional.interpolate(v.float(), scale_factor=2).to(torch.uint8) if k.startswith("observation.images") else v)
        for k, v in batch.items()
    }
    assert torch.isfinite(policy.predict_action_chunk(bigger, noise=noise)["action"]).all()


def _overfit(variant: str, steps: int) -> tuple[float, float]:
    torch.manual_seed(0)
    cfg = tiny_config(variant)
    gen = torch.Generator().manual_seed(0)
    batch = synthetic_batch(cfg, 4, gen)
    batch["action"][..., 7:13] /= 5.0  # wrenches of about 1 N: fallback normalisation by FORCE_SCALE
    policy = build_policy(cfg, list(SYNTHETIC_PROMPTS))
    eval_noise = torch.randn(8, 4, cfg.chunk_size, cfg.model_action_dim, generator=gen)
    eval_time = policy.sample_time(32, generator=gen).view(8, 4)

    def eval_loss() -> float:
        policy.eval()
        with torch.no_grad():
            return float(np.mean([policy(batch, noise=n, time=t)[0].item() for n, t in zip(eval_noise, eval_time)]))

    before = eval_loss()
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3, weight_decay=0.0)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    policy.train()
    for _ in range(steps):
        loss, _ = policy(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        opt.step()
        sched.step()
    return before, eval_loss()


@pytest.mark.parametrize("variant", ["forcevla2", "pi0"])
def test_overfits_a_tiny_dataset(variant):
    before, after = _overfit(variant, steps=400)
    assert after <= before / 10.0, f"{variant}: loss {before:.3f} -> {after:.3f}"


def test_accepts_the_dataset_layers_statistics():
    # fvla_drake.data writes LeRobot statistics (count as a list, extra quantiles); the policy
    # reads them as they are, e.g. {**reader.stats(), "action": reader.action_chunk_stats()}.
    from fvla_drake.data.lerobot_v3 import numeric_stats

    cfg = tiny_config("pi05")
    batch = synthetic_batch(cfg, 16, torch.Generator().manual_seed(0))
    stats = {k: numeric_stats(batch[k].reshape(-1, batch[k].shape[-1]).numpy()) for k in ("observation.state", "action")}
    policy = build_policy(cfg, list(SYNTHETIC_PROMPTS), stats=stats)
    lo = torch.tensor(stats["action"]["q01"], dtype=torch.float32)[list(cfg.action_indices)]
    hi = torch.tensor(stats["action"]["q99"], dtype=torch.float32)[list(cfg.action_indices)]
    target, _ = policy.processor.prepare_targets(batch)
    raw = batch["action"][..., list(cfg.action_indices)]
    spread = torch.where((hi - lo) / 2 < cfg.min_norm_spread, torch.ones_like(lo), (hi - lo) / 2)
    torch.testing.assert_close(target, (raw - (lo + hi) / 2) / spread)
    assert torch.isfinite(policy(batch)[0])


@pytest.mark.parametrize("variant,tokens", [("forcevla2", 3), ("moe_vm", 2), ("inject_vlm", 1), ("fp", 0)])
def test_transition_head_reads_the_proprioceptive_tokens(variant, tokens):
    policy, batch = make_policy(variant)
    cfg = policy.config
    assert cfg.transition_head_tokens == tokens
    extra = cfg.expert_width if cfg.state_encoding == "suffix_token" else 0    # fp: pi0's state token
    assert policy.model.transition_head[1].in_features == cfg.expert_width + tokens * cfg.vlm_width + extra
    pooled, _ = make_policy(variant, transition_head_input="pooled")
    assert pooled.model.transition_head[1].in_features == cfg.expert_width
    # the s_t of one sample does not depend on its batch mate
    policy.eval()
    both = policy.predict_transition(batch)["transition"]
    alone = policy.predict_transition({k: v[:1] for k, v in batch.items()})["transition"]
    torch.testing.assert_close(both[:1], alone, rtol=1e-5, atol=1e-6)


# ------------------------------------------------------------------ the visual front end
def test_keypoint_readout_gives_k_tokens_per_view_and_learns():
    policy, batch = make_policy("forcevla2", vision_readout="keypoints", vision_keypoints=3)
    cfg = policy.config
    assert cfg.num_vision_tokens == 3 * len(cfg.camera_names)
    images = torch.rand(4, 3, cfg.image_size, cfg.image_size) * 2 - 1
    tokens = policy.model.vision(images)
    assert tokens.shape == (4, 3, cfg.vlm_width)
    kp = policy.model.vision.keypoints(images)
    assert kp.shape == (4, 3, 2) and bool((kp.abs() <= 1).all())
    loss, _ = policy(batch)
    loss.backward()
    for name in ("heat.weight", "proj.weight", "log_temperature", "features.0.weight"):
        grad = dict(policy.model.vision.named_parameters())[name].grad
        assert grad is not None and float(grad.abs().sum()) > 0, name


def test_a_keypoint_follows_what_its_heat_map_responds_to():
    """Spatial softmax: a keypoint whose heat map reads brightness sits on a bright spot, wherever it is."""
    from fvla_drake.policy.layers import KeypointVisionEncoder

    enc = KeypointVisionEncoder((4,), patch=4, width=8, keypoints=1)
    with torch.no_grad():
        enc.features[0].weight.fill_(1.0 / 48)          # the 4x4 stem averages brightness
        enc.features[0].bias.zero_()
        enc.features[1].weight.fill_(1.0)               # GroupNorm keeps the bright cell brightest
        enc.features[1].bias.zero_()
        enc.heat.weight.fill_(1.0)
        enc.heat.bias.zero_()
        enc.log_temperature.fill_(3.0)
    for row, col in ((2, 3), (5, 1)):                   # cell (row, col) of the 8 x 8 map of a 32 px image
        img = -torch.ones(1, 3, 32, 32)
        img[..., 4 * row:4 * row + 4, 4 * col:4 * col + 4] = 1.0
        x, y = enc.keypoints(img)[0, 0].tolist()
        assert x == pytest.approx((col + 0.5) / 4 - 1, abs=0.05) and y == pytest.approx((row + 0.5) / 4 - 1, abs=0.05)


def test_gelu_form_is_a_config_field_and_older_checkpoints_keep_tanh(tmp_path):
    import json

    from fvla_drake.policy import load_pretrained
    from fvla_drake.policy.layers import MLP

    policy, batch = make_policy("forcevla2")
    assert policy.config.gelu_approximate == "none"
    assert {m.approximate for m in policy.modules() if isinstance(m, (MLP, torch.nn.GELU))} == {"none"}
    tanh, _ = make_policy("forcevla2", gelu_approximate="tanh")
    assert {m.approximate for m in tanh.modules() if isinstance(m, (MLP, torch.nn.GELU))} == {"tanh"}
    tanh.eval().save_pretrained(tmp_path / "old")
    doc = json.loads((tmp_path / "old/config.json").read_text())
    del doc["config"]["gelu_approximate"]
    (tmp_path / "old/config.json").write_text(json.dumps(doc))
    old = load_pretrained(tmp_path / "old")
    assert old.config.gelu_approximate == "tanh"
    with torch.no_grad():
        torch.testing.assert_close(tanh.predict_transition(batch)["transition"],
                                   old.predict_transition(batch)["transition"], rtol=0, atol=0)
    with pytest.raises(ValueError, match="gelu_approximate"):
        tiny_config("forcevla2", gelu_approximate="erf")


def test_optimizer_is_torch_fused_adamw_on_the_cpu():
    policy, _ = make_policy("forcevla2")
    opt = policy.make_optimizer()
    assert isinstance(opt, torch.optim.AdamW) and opt.defaults["fused"] is True


@pytest.mark.parametrize("variant", ALL_VARIANTS)
def test_every_variant_runs_on_keypoint_tokens(variant):
    policy, batch = make_policy(variant, vision_readout="keypoints", vision_keypoints=4)
    loss, _ = policy(batch)
    assert torch.isfinite(loss)
    out = policy.eval().predict_action_chunk({k: v for k, v in batch.items() if k not in ("action", "action_is_pad")},
                                             generator=torch.Generator().manual_seed(0))
    assert all(torch.isfinite(v).all() for v in out.values() if torch.is_tensor(v))
    with pytest.raises(ValueError, match="vision_keypoints"):
        tiny_config(variant, vision_readout="keypoints", vision_keypoints=0)


def _chunk(policy: ForceVLA2Policy, batch: dict, traced: bool) -> dict:
    policy.traced_inference = traced
    return policy.predict_action_chunk(batch, generator=torch.Generator().manual_seed(3))


def _assert_same_bytes(a: dict, b: dict) -> None:
    exact = dict(rtol=0.0, atol=0.0, equal_nan=True)
    for key in ("action", "transition"):
        torch.testing.assert_close(a[key], b[key], **exact)
    for group in ("gates", "group_gates"):
        for name in a[group]:
            torch.testing.assert_close(a[group][name], b[group][name], **exact)


def _traces(policy: ForceVLA2Policy) -> list[str]:
    return sorted(key[0][0] for key, graph in policy.__dict__.get("_graphs", {}).items() if graph is not None)


@pytest.mark.parametrize("variant", ALL_VARIANTS)
def test_traced_inference_gives_the_eager_bytes(variant):
    policy, batch = make_policy(variant)
    open_gates(policy)
    policy.eval()
    eager = _chunk(policy, batch, traced=False)
    assert _traces(policy) == []
    first = _chunk(policy, batch, traced=True)           # eager, and traced
    later = [_chunk(policy, batch, traced=True) for _ in range(3)]   # the traces (profiled, then optimised)
    assert _traces(policy) == ["flow", "vlm"]
    _assert_same_bytes(eager, first)
    for out in later:
        _assert_same_bytes(eager, out)
    other = synthetic_batch(policy.config, 2, torch.Generator().manual_seed(9))   # same shapes, other data
    _assert_same_bytes(_chunk(policy, other, traced=False), _chunk(policy, other, traced=True))
    transition = policy.predict_transition(other)
    torch.testing.assert_close(transition["transition"], _chunk(policy, other, traced=True)["transition"],
                               rtol=0.0, atol=0.0)


def test_later_chunks_replay_the_trace_without_python():
    policy, batch = make_policy("forcevla2")
    policy.eval()
    expected = _chunk(policy, batch, traced=True)

    def boom(*args, **kwargs):
        raise AssertionError("the eager network ran")

    policy.model.velocity = boom                     # what FlowLoop and PrefixVLM call when eager
    policy.model.run_vlm = boom
    _assert_same_bytes(expected, _chunk(policy, batch, traced=True))
    with pytest.raises(AssertionError, match="eager network ran"):
        _chunk(policy, batch, traced=False)
    with pytest.raises(AssertionError, match="eager network ran"):       # a new signature: eager first
        _chunk(policy, synthetic_batch(policy.config, 3, torch.Generator().manual_seed(0)), traced=True)


def test_traces_follow_the_weights_and_are_not_copied():
    policy, batch = make_policy("forcevla2")
    policy.eval()
    _chunk(policy, batch, traced=True)
    with torch.no_grad():                            # what an optimizer step between evaluations does
        for p in policy.parameters():
            p.mul_(1.05)
    _chunk(policy, batch, traced=True)
    assert _traces(policy) == ["flow", "vlm"]
    _assert_same_bytes(_chunk(policy, batch, traced=False), _chunk(policy, batch, traced=True))
    import copy
    import pickle

    assert "_graphs" not in copy.deepcopy(policy).__dict__          # EMA copies, worker processes
    assert "_graphs" not in pickle.loads(pickle.dumps(policy)).__dict__
    policy.to(torch.float32)                         # .to / .half / .cuda may replace the parameters
    assert _traces(policy) == []


def test_a_trace_that_differs_from_eager_is_not_used():
    from fvla_drake.policy.modeling import FlowLoop, trace_exactly

    policy, batch = make_policy("forcevla2")
    policy.eval()
    with torch.inference_mode():
        cond = policy.model.encode(policy.processor.prepare_inputs(batch))
        loop = FlowLoop(policy.model, policy.config.num_inference_steps)
        args = loop.arguments(fixed_noise(policy, 2), cond)
        out = loop(*args)
        assert trace_exactly(loop, args, out) is not None
        assert trace_exactly(loop, args, out + 1e-7) is None
        assert trace_exactly(loop, args, out.double()) is None


def test_the_residual_moe_passes_its_input_through():
    from fvla_drake.policy.layers import CrossScaleMoE

    torch.manual_seed(0)
    x = torch.randn(2, 5, 16)
    groups = torch.tensor([0, 0, 1, 2, 2])
    valid = torch.ones(2, 5, dtype=torch.bool)
    plain = CrossScaleMoE(16, 32, "topk", 1, 1.0, 1e-6, "layernorm")
    residual = CrossScaleMoE(16, 32, "topk", 1, 1.0, 1e-6, "layernorm", residual=True)
    residual.load_state_dict(plain.state_dict())
    out_plain, w_plain, _ = plain(x, groups, valid)
    out_res, w_res, _ = residual(x, groups, valid)
    torch.testing.assert_close(out_res, x + out_plain)
    torch.testing.assert_close(w_res, w_plain)
    # the router still learns from the task loss: the expert part is scaled by its weight
    policy, batch = make_policy("forcevla2", moe_residual=True)
    loss, _ = policy(batch)
    loss.backward()
    assert policy.model.moe.residual and policy.model.moe.gate.weight.grad.abs().sum() > 0
    assert tiny_config("forcevla2").moe_residual is False        # eq. 6 as written is the default
