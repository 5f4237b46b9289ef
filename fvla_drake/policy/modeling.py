"""The ForceVLA2 policy network, its baselines and ablations (paper section 3, eqs. 1-9).

`FlowMatchingVLA` is the network; `ForceVLA2Policy` wraps it with its processor
(normalisation + tokenizer) and exposes the API that training and the Drake PolicySystem
call:

- ``forward(batch) -> (loss, info)``: flow-matching loss (+ transition loss, + MoE
  load-balancing loss), info = floats to log;
- ``predict_action_chunk(batch, generator=None) -> {"action": [B, H, 14], "transition": [B],
  "gates": {"visual", "state", "force"} each [B]}`` (ACP adds ``"acp"`` [B, H, 12]);
- ``predict_transition(batch) -> {"transition", "gates"}``: the same two from the conditioning
  alone (no flow steps), for the closed loop's every-step transition check;
- ``save_pretrained(dir)`` / ``from_pretrained(dir)`` (`load_pretrained(dir)`), from
  `checkpoint.PretrainedPolicy` (the file format lives in checkpoint.py).

Data flow (ForceVLA2, the default):

1. VLM expert. Each view -> conv encoder -> 6 x 6 tokens (+ 2-D position and camera
   embeddings) = Z_v; the tokens of [task; SEP; force prompt] -> embedding + position = Z_l;
   a bidirectional transformer over E_in = [Z_v; Z_l] gives E (eq. 1).
2. Multimodal encoder. E_P = phi_P([p; tau_p]) (tau_p: the time since the force prompt
   started, `prompt_time_input`), E_F = phi_F(f_raw) (eqs. 2-3); E_state = [E_P; E_F];
   E'_state = CrossAttn(E_state, E) (eq. 4); E_cond = [E; E'_state; E_F] (eq. 5).
3. Cross-scale MoE: E_MoE = sum_m w_m Expert_m(E_cond), m in {visual, state, force} (eq. 6),
   projected to the action expert's width. This is the conditioning, computed once per
   inference together with each action-expert layer's cross-attention K/V (openpi's
   KV cache of the prefix).
4. Flow-matching action expert (eqs. 7-8): H action tokens (+ time) with self-attention,
   cross-attention onto the conditioning and MLPs predict the velocity; 10 Euler steps
   from t = 1 (noise) to t = 0 give the chunk a = [dp; f; gripper].
5. Transition head: s_t = sigmoid(MLP([mean of the conditioning tokens; E'_state; E_F]))
   (section 3.2.2; `transition_head_input`).

The baselines reuse the same modules; `configuration.VARIANTS` says which pathway each uses.
Only the modules that a variant uses are built, so e.g. pi0 has no force parameters at all.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fvla_drake.policy.checkpoint import PretrainedPolicy
from fvla_drake.policy.configuration import COND_GROUPS, TOKEN_GROUPS, PolicyConfig, make_config
from fvla_drake.policy.layers import (
    INIT_STD,
    ActionExpertBlock,
    AdaptiveNorm,
    ConvVisionEncoder,
    KeypointVisionEncoder,
    CrossAttentionBlock,
    CrossScaleMoE,
    ForceVLAFusion,
    TransformerBlock,
    make_norm,
    set_gelu_approximate,
    sinusoidal_embedding,
)
from fvla_drake.policy.normalize import Stats
from fvla_drake.policy.processor import PolicyInputs, PolicyProcessor
from fvla_drake.policy.tokenizer import WordTokenizer

GATE_NAMES: tuple[str, ...] = COND_GROUPS
"""Names of the cross-scale MoE experts, in order: visual, state, force."""


@dataclass
class Conditioning:
    """Everything the flow steps need, computed once per inference."""

    kv: list[tuple[Tensor, Tensor]]
    """Cross-attention K, V of the conditioning for each action-expert layer."""
    cond_mask: Tensor | None
    """[B, 1, 1, N_cond] bool key mask, None when no token is padding."""
    state_token: Tensor | None
    """[B, 1, W] pi0's state token (suffix_token variants), else None."""
    fused_add: Tensor | None
    """[B, H, W] ForceVLA's fusion output added to the action expert outputs, else None."""
    transition_logit: Tensor | None
    """[B] logit of s_t, None for variants without the transition head."""
    gates: Tensor | None
    """[B, 3] mean routing weight of each expert over the valid tokens, None without CM."""
    aux_loss: Tensor | None
    """Load-balancing loss of the (cross-scale or ForceVLA) MoE."""
    limoe_load: Tensor | None = None
    """[experts] fraction of tokens routed to each ForceVLA expert."""
    group_gates: Tensor | None = None
    """[B, 4, 3] mean routing weight of each expert over the valid tokens of each TOKEN_GROUPS
    group (NaN where a sample has no token of the group), None without CM."""


def _text_all_valid(inputs: PolicyInputs) -> bool:
    """No text token of the batch is padding (PolicyInputs.text_all_valid, else read from the mask)."""
    if inputs.text_all_valid is not None:
        return inputs.text_all_valid
    return bool(inputs.text_valid.all())


class FlowMatchingVLA(nn.Module):
    """The network of one variant; see the module docstring for the data flow."""

    def __init__(self, config: PolicyConfig):
        super().__init__()
        cfg = self.config = config.validate()
        if cfg.vocab_size < 1:
            raise ValueError("config.vocab_size is not set: build the policy with its tokenizer")
        d, w = cfg.vlm_width, cfg.expert_width
        n_views = len(cfg.camera_names)

        # VLM expert (eq. 1)
        if cfg.vision_readout == "keypoints":
            self.vision = KeypointVisionEncoder(cfg.vision_channels, cfg.vision_stem_patch, d, cfg.vision_keypoints)
        else:
            self.vision = ConvVisionEncoder(cfg.vision_channels, cfg.vision_stem_patch, d)
        if cfg.vision_frozen:        # the pretrained part: the whole grid encoder, the keypoints' conv stack
            (self.vision.features if cfg.vision_readout == "keypoints" else self.vision).requires_grad_(False)
        self.vision_pos = nn.Parameter(torch.randn(1, cfg.vision_tokens_per_view, d) * INIT_STD)
        self.camera_embed = nn.Parameter(torch.randn(n_views, 1, d) * INIT_STD)
        self.text_embed = nn.Embedding(cfg.vocab_size, d)
        nn.init.normal_(self.text_embed.weight, std=INIT_STD)
        self.text_pos = nn.Parameter(torch.randn(1, cfg.max_text_tokens, d) * INIT_STD)
        if cfg.vlm_force_tokens > 0:
            # phi_F into the VLM pathway (one token), or ACP's wrench-history tokens.
            self.vlm_force_in = nn.Linear(cfg.force_dim, d)
            self.vlm_force_pos = nn.Parameter(torch.randn(1, cfg.vlm_force_tokens, d) * INIT_STD)
        self.vlm = nn.ModuleList(
            TransformerBlock(d, cfg.vlm_heads, cfg.mlp_ratio, cfg.norm_eps, cfg.norm_type) for _ in range(cfg.vlm_depth)
        )
        self.vlm_norm = make_norm(d, cfg.norm_eps, cfg.norm_type)

        # Multimodal encoder (eqs. 2-5)
        self.uses_encoder = cfg.state_encoding == "multimodal_encoder"
        if self.uses_encoder:
            if "state" in cfg.cond_tokens:
                self.phi_P = nn.Linear(cfg.state_input_dim, d)
                self.encoder = nn.ModuleList(
                    CrossAttentionBlock(d, cfg.vlm_heads, cfg.mlp_ratio, cfg.norm_eps, cfg.norm_type) for _ in range(cfg.encoder_depth)
                )
            if (cfg.force_in_encoder_state and "state" in cfg.cond_tokens) or "force" in cfg.cond_tokens:
                self.phi_F = nn.Linear(cfg.force_dim, d)
        # Cross-scale MoE (eq. 6)
        if cfg.cross_moe:
            self.moe = CrossScaleMoE(
                d,
                int(d * cfg.moe_hidden_mult),
                cfg.moe_gating,
                cfg.moe_top_k,
                cfg.moe_modality_prior,
                cfg.norm_eps,
                cfg.norm_type,
                phase_gate=cfg.moe_phase_gate,
                residual=cfg.moe_residual,
            )
        # eq. 6's weighted sum reaches the projection unnormalised, so its weights matter
        out_norm = (nn.Identity() if cfg.cross_moe and cfg.moe_output == "weighted_sum"
                    else make_norm(d, cfg.norm_eps, cfg.norm_type))
        self.cond_proj = nn.Sequential(out_norm, nn.Linear(d, w))
        # ForceVLA's fusion
        if cfg.force_fusion == "limoe":
            self.limoe = ForceVLAFusion(
                d,
                cfg.vlm_heads,
                cfg.mlp_ratio,
                cfg.norm_eps,
                cfg.norm_type,
                cfg.force_dim,
                w,
                cfg.limoe_num_experts,
                cfg.limoe_top_k,
                cfg.limoe_router_jitter,
                cfg.limoe_capacity_factor,
            )
        # Transition head (section 3.2.2)
        if cfg.predict_transition:
            head_in = w + d * cfg.transition_head_tokens
            if cfg.transition_head_input == "pooled_and_tokens" and cfg.state_encoding == "suffix_token":
                head_in += w
            self.transition_head = nn.Sequential(
                make_norm(head_in, cfg.norm_eps, cfg.norm_type), nn.Linear(head_in, w), nn.GELU(approximate="tanh"),
                nn.Linear(w, 1),
            )

        # Action expert (eqs. 7-8)
        a_dim = cfg.model_action_dim
        self.action_in = nn.Linear(a_dim, w)
        self.action_pos = nn.Parameter(torch.randn(1, cfg.chunk_size, w) * INIT_STD)
        if cfg.time_conditioning == "mlp":
            self.action_time_mlp = nn.Sequential(nn.Linear(2 * w, w), nn.SiLU(), nn.Linear(w, w))
        else:
            self.time_mlp = nn.Sequential(nn.Linear(w, w), nn.SiLU(), nn.Linear(w, w), nn.SiLU())
        if cfg.state_encoding == "suffix_token":
            self.state_in = nn.Linear(cfg.state_input_dim, w)
        self.expert = nn.ModuleList(
            ActionExpertBlock(
                w, cfg.expert_heads, cfg.mlp_ratio, cfg.norm_eps, cfg.norm_type, cfg.time_conditioning == "adarms"
            )
            for _ in range(cfg.expert_depth)
        )
        if cfg.time_conditioning == "adarms":
            self.expert_norm = AdaptiveNorm(w, w, cfg.norm_eps, cfg.norm_type)
        else:
            self.expert_norm = make_norm(w, cfg.norm_eps, cfg.norm_type)
        self.action_out = nn.Linear(w, a_dim)
        set_gelu_approximate(self, cfg.gelu_approximate)

    # --- conditioning (once per inference) -------------------------------------------------
    def embed_prefix(self, inputs: PolicyInputs) -> tuple[Tensor, Tensor]:
        """E_in = [Z_v; Z_l; (force tokens)] [B, N, D] and its validity [B, N]."""
        cfg = self.config
        if inputs.image_features is not None:     # a frozen conv stack's cached feature maps
            b, v = inputs.image_features.shape[:2]
            z_v = self.vision.readout(inputs.image_features.flatten(0, 1))
        else:
            b, v = inputs.images.shape[:2]
            z_v = self.vision(inputs.images.flatten(0, 1))
        z_v = z_v.view(b, v, -1, cfg.vlm_width)
        z_v = (z_v + self.vision_pos[:, None] + self.camera_embed[None]).flatten(1, 2)
        z_l = self.text_embed(inputs.tokens) + self.text_pos[:, : inputs.tokens.shape[1]]
        parts = [z_v, z_l]
        valid = [torch.ones(z_v.shape[:2], dtype=torch.bool, device=z_v.device), inputs.text_valid]
        if cfg.vlm_force_tokens > 0:
            forces = inputs.force_history if cfg.uses_force_history else inputs.force[:, None, :]
            parts.append(self.vlm_force_in(forces) + self.vlm_force_pos)
            valid.append(torch.ones(forces.shape[:2], dtype=torch.bool, device=z_v.device))
        return torch.cat(parts, dim=1), torch.cat(valid, dim=1)

    def run_vlm(self, inputs: PolicyInputs) -> tuple[Tensor, Tensor]:
        """E = VLM(E_in) [B, N, D] and its validity [B, N] (eq. 1)."""
        x, valid = self.embed_prefix(inputs)
        mask = None if _text_all_valid(inputs) else valid[:, None, None, :]
        for block in self.vlm:
            x = block(x, mask)
        return self.vlm_norm(x), valid

    def encode(self, inputs: PolicyInputs, train: bool = False,
               prefix: tuple[Tensor, Tensor] | None = None) -> Conditioning:
        """The conditioning of the flow: VLM, multimodal encoder, MoE, K/V, transition.
        `prefix`: ``run_vlm(inputs)`` when the caller has computed it already."""
        cfg = self.config
        E, valid = self.run_vlm(inputs) if prefix is None else prefix
        bsz = E.shape[0]
        all_valid = _text_all_valid(inputs)          # E's validity: its text tokens' (a Python bool)
        e_report = self._prefix_report_groups(E.shape[1])
        groups_of = {name: i for i, name in enumerate(COND_GROUPS)}
        parts, part_valid, part_groups, report = [], [], [], []
        head_tokens = []  # the proprioceptive tokens the s_t head reads beside the pooled E_cond
        if self.uses_encoder:
            e_f = self.phi_F(inputs.force)[:, None, :] if hasattr(self, "phi_F") else None
            for name in cfg.cond_tokens:
                if name == "visual":
                    tokens, tok_valid = E, valid
                    report += e_report
                elif name == "state":
                    e_p = self.phi_P(inputs.state)[:, None, :]
                    e_state = torch.cat([e_p, e_f], dim=1) if cfg.force_in_encoder_state else e_p
                    mask = None if all_valid else valid[:, None, None, :]
                    for block in self.encoder:
                        e_state = block(e_state, E, mask)
                    tokens, tok_valid = e_state, torch.ones(e_state.shape[:2], dtype=torch.bool, device=E.device)
                    head_tokens.append(e_state)
                    report += [TOKEN_GROUPS.index("state")] * e_state.shape[1]
                else:
                    tokens, tok_valid = e_f, torch.ones(bsz, 1, dtype=torch.bool, device=E.device)
                    head_tokens.append(e_f)
                    report += [TOKEN_GROUPS.index("force")]
                parts.append(tokens)
                part_valid.append(tok_valid)
                part_groups.append(torch.full((tokens.shape[1],), groups_of[name], dtype=torch.long, device=E.device))
            cond, cond_valid = torch.cat(parts, dim=1), torch.cat(part_valid, dim=1)
            groups = torch.cat(part_groups)
            cond_all_valid = all_valid or "visual" not in cfg.cond_tokens
        else:
            cond, cond_valid = E, valid
            groups = torch.zeros(E.shape[1], dtype=torch.long, device=E.device)
            cond_all_valid, report = all_valid, e_report

        gates = aux = group_gates = None
        if cfg.cross_moe:
            cond, weights, aux = self.moe(cond, groups, cond_valid)
            vw = cond_valid.to(weights.dtype)[..., None]
            gates = (weights * vw).sum(1) / vw.sum(1).clamp_min(1.0)
            group_gates = self._group_gates(weights, cond_valid, report)
        cond = self.cond_proj(cond)

        state_token = self.state_in(inputs.state)[:, None, :] if cfg.state_encoding == "suffix_token" else None
        transition_logit = None
        if cfg.predict_transition:
            vw = cond_valid.to(cond.dtype)[..., None]
            head_in = [(cond * vw).sum(1) / vw.sum(1).clamp_min(1.0)]
            if cfg.transition_head_input == "pooled_and_tokens":
                head_in += [t.flatten(1) for t in head_tokens]
                if state_token is not None:
                    head_in.append(state_token[:, 0])
            transition_logit = self.transition_head(torch.cat(head_in, dim=-1)).squeeze(-1)

        fused_add = limoe_load = None
        if cfg.force_fusion == "limoe":
            fused_add, limoe_load, aux = self.limoe(E, valid, inputs.force, cfg.chunk_size, train)

        cond_mask = None if cond_all_valid else cond_valid[:, None, None, :]
        kv = [block.cross_attn.project_kv(cond) for block in self.expert]
        return Conditioning(kv, cond_mask, state_token, fused_add, transition_logit, gates, aux, limoe_load,
                            group_gates)

    def _prefix_report_groups(self, n: int) -> list[int]:
        """The TOKEN_GROUPS index of each of E's `n` tokens: [images; text; VLM force tokens]."""
        n_img, n_txt = self.config.num_vision_tokens, self.config.max_text_tokens
        g = TOKEN_GROUPS.index
        return ([g("visual")] * min(n_img, n) + [g("text")] * max(0, min(n_txt, n - n_img))
                + [g("force")] * max(0, n - n_img - n_txt))

    def _group_gates(self, weights: Tensor, valid: Tensor, report: list[int]) -> Tensor:
        """[B, 4, 3] routing weights averaged per TOKEN_GROUPS group (see Conditioning);
        `report` is each conditioning token's group."""
        groups = torch.tensor(report, dtype=torch.long, device=weights.device)
        onehot = torch.nn.functional.one_hot(groups, len(TOKEN_GROUPS)).to(weights.dtype)   # [N, 4]
        mask = onehot[None] * valid.to(weights.dtype)[..., None]                           # [B, N, 4]
        total = torch.einsum("bng,bne->bge", mask, weights)
        count = mask.sum(1)[..., None]
        return torch.where(count > 0, total / count.clamp_min(1.0), torch.full_like(total, float("nan")))

    # --- one flow step ------------------------------------------------------------------------
    def velocity(self, x_t: Tensor, t: Tensor, cond: Conditioning) -> Tensor:
        """v_theta(x_t, t | conditioning) [B, H, A]; `t` [B] flow time (1 = noise)."""
        cfg = self.config
        w = cfg.expert_width
        t_emb = sinusoidal_embedding(t, w, cfg.time_min_period, cfg.time_max_period)
        a_emb = self.action_in(x_t)
        time_cond = None
        if cfg.time_conditioning == "mlp":
            t_tok = t_emb[:, None, :].expand(-1, a_emb.shape[1], -1)
            tokens = self.action_time_mlp(torch.cat([a_emb, t_tok], dim=-1))
        else:
            time_cond = self.time_mlp(t_emb)
            tokens = a_emb
        tokens = tokens + self.action_pos[:, : tokens.shape[1]]
        self_mask = None
        n_prefix = 0
        if cond.state_token is not None:
            tokens = torch.cat([cond.state_token, tokens], dim=1)
            n_prefix = 1
            n = tokens.shape[1]
            # pi0: the state token attends only to itself; actions attend to all suffix tokens.
            self_mask = torch.ones(n, n, dtype=torch.bool, device=tokens.device)
            self_mask[0, 1:] = False
        for block, kv in zip(self.expert, cond.kv):
            tokens = block(tokens, kv, self_mask, cond.cond_mask, time_cond)
        if cfg.time_conditioning == "adarms":
            out, _ = self.expert_norm(tokens, time_cond)
        else:
            out = self.expert_norm(tokens)
        out = out[:, n_prefix:]
        if cond.fused_add is not None:
            out = out + cond.fused_add
        return self.action_out(out)


MAX_TRACED_GRAPHS = 8
"""Traced signatures kept per policy (a closed loop uses two: its VLM and its flow, at batch 1)."""


def _signature(args: tuple[Tensor, ...]) -> tuple:
    return tuple((tuple(a.shape), a.dtype, a.device, a.is_contiguous()) for a in args)


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, Tensor):
        return isinstance(b, Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    return isinstance(a, tuple) and isinstance(b, tuple) and len(a) == len(b) and all(map(_same, a, b))


def trace_exactly(module: nn.Module, args: tuple[Tensor, ...], expected: Any):
    """`module` traced on `args` (`torch.jit.trace`; its parameters shared, not copied), or None
    when tracing fails or the trace does not reproduce `expected`, the eager output on `args`,
    bit for bit (dtype and every element). TorchScript's executor profiles a graph's first run and
    runs an optimised plan from the second on, so both runs are checked."""
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")          # torch.jit's deprecation notice and tracer notes
            graph = torch.jit.trace(module, args, check_trace=False)
            outs = [graph(*args) for _ in range(1 + max(1, torch._C._jit_get_num_profiled_runs()))]
    except Exception:                                # an operator or a branch the tracer cannot record
        return None
    return graph if all(_same(out, expected) for out in outs) else None


class PrefixVLM(nn.Module):
    """`FlowMatchingVLA.run_vlm` as a module of tensors only, so that inference can trace it.

    ``forward(*tensors) -> (E, valid)`` takes the `PolicyInputs` fields the VLM reads (the images
    or cached feature maps, the tokens and their validity, the force inputs a variant's VLM
    reads), in the order of `names`; whether the text holds padding is fixed per instance.
    """

    FIELDS = ("images", "image_features", "tokens", "text_valid", "force", "force_history")

    def __init__(self, model: "FlowMatchingVLA", inputs: PolicyInputs):
        super().__init__()
        self.model = model
        self.names = tuple(n for n in self.FIELDS if getattr(inputs, n) is not None)
        self.all_valid = _text_all_valid(inputs)

    def key(self) -> tuple:
        return ("vlm", self.names, self.all_valid)

    def arguments(self, inputs: PolicyInputs) -> tuple[Tensor, ...]:
        return tuple(getattr(inputs, n) for n in self.names)

    def forward(self, *tensors: Tensor) -> tuple[Tensor, Tensor]:
        f = dict(zip(self.names, tensors))
        inputs = PolicyInputs(images=f.get("images"), tokens=f["tokens"], text_valid=f["text_valid"], state=None,
                              force=f.get("force"), force_history=f.get("force_history"),
                              text_all_valid=self.all_valid, image_features=f.get("image_features"))
        return self.model.run_vlm(inputs)


class FlowLoop(nn.Module):
    """Inference's Euler integration of the flow as one module, so that inference can trace it.

    ``forward(x, *conditioning)`` runs `steps` Euler steps of ``velocity`` from t = 1 to t = 0
    on x [B, H, A]; the conditioning tensors (the key mask, pi0's state token and ForceVLA's
    fusion output where they exist, then each action-expert layer's K and V) are arguments,
    not captured, so one trace serves every observation of the same shapes.
    """

    def __init__(self, model: "FlowMatchingVLA", steps: int, velocity=None):
        super().__init__()
        self.model = model
        self.steps = steps
        self.velocity = velocity or model.velocity
        self.layout: tuple[bool, ...] = (False, False, False)

    def key(self) -> tuple:
        return ("flow", self.layout)

    def arguments(self, x: Tensor, cond: Conditioning) -> tuple[Tensor, ...]:
        """(x, [cond_mask], [state_token], [fused_add], K_1, V_1, ...); sets `layout`."""
        extra = (cond.cond_mask, cond.state_token, cond.fused_add)
        self.layout = tuple(e is not None for e in extra)
        return (x, *(e for e in extra if e is not None), *(t for kv in cond.kv for t in kv))

    def forward(self, x: Tensor, *tensors: Tensor) -> Tensor:
        it = iter(tensors)
        mask, state_token, fused_add = (next(it) if has else None for has in self.layout)
        rest = list(it)
        kv = [(rest[i], rest[i + 1]) for i in range(0, len(rest), 2)]
        cond = Conditioning(kv, mask, state_token, fused_add, None, None, None)
        dt = -1.0 / self.steps
        for k in range(self.steps):
            t = torch.full((x.shape[0],), 1.0 - k / self.steps, device=x.device)
            x = x + dt * self.velocity(x, t, cond)
        return x


class ForceVLA2Policy(PretrainedPolicy, nn.Module):
    """A policy of one variant: processor (normalisation, tokenizer) + `FlowMatchingVLA`.

    Build with `build_policy(...)` or `ForceVLA2Policy(config, tokenizer, stats)`; load with
    `load_pretrained(dir)` (= `from_pretrained`); save with ``save_pretrained(dir)`` (both from
    `checkpoint.PretrainedPolicy`, which holds the file format). Call ``.eval()`` before inference, ``.train()`` for training.
    """

    def __init__(self, config: PolicyConfig, tokenizer: WordTokenizer, stats: Stats | None = None):
        super().__init__()
        if config.vocab_size == 0:
            config = PolicyConfig.from_dict({**config.to_dict(), "vocab_size": tokenizer.vocab_size})
        if config.vocab_size != tokenizer.vocab_size:
            raise ValueError(
                f"config.vocab_size={config.vocab_size} but the tokenizer has {tokenizer.vocab_size} tokens"
            )
        self.config = config.validate()
        self.processor = PolicyProcessor(self.config, tokenizer, stats)
        self.model = FlowMatchingVLA(self.config)
        self.traced_inference = True
        """Run inference's VLM and flow steps as traced graphs on a CPU (`_traced`: the same bytes
        as eager, checked on the first call of each signature). False: eager at every call."""

    def _apply(self, fn, recurse=True):
        # .to() / .half() / .cuda() may give the parameters new tensors: traces are rebuilt.
        self.__dict__.pop("_graphs", None)
        return super()._apply(fn, recurse)

    def __getstate__(self):
        # Pickling and deepcopy (EMA, worker processes) leave the traces behind.
        state = self.__dict__.copy()
        state.pop("_graphs", None)
        return state

    @property
    def tokenizer(self) -> WordTokenizer:
        return self.processor.tokenizer

    @property
    def stats(self) -> Stats:
        return self.processor.stats

    # --- training -------------------------------------------------------------------------
    def sample_time(self, batch_size: int, generator: torch.Generator | None = None) -> Tensor:
        """t ~ Beta(1.5, 1) * 0.999 + 0.001 (openpi), [B]."""
        cfg = self.config
        device = self.processor.device
        # Beta(a, b) = X / (X + Y) with X ~ Gamma(a), Y ~ Gamma(b); torch's Beta takes no generator.
        if generator is None:
            t = torch.distributions.Beta(cfg.time_beta_alpha, cfg.time_beta_beta).sample((batch_size,))
        else:
            x = torch._standard_gamma(torch.full((batch_size,), cfg.time_beta_alpha), generator=generator)
            y = torch._standard_gamma(torch.full((batch_size,), cfg.time_beta_beta), generator=generator)
            t = x / (x + y)
        return (t * cfg.time_scale + cfg.time_offset).to(device)

    def forward(
        self, batch: Mapping[str, Any], noise: Tensor | None = None, time: Tensor | None = None
    ) -> tuple[Tensor, dict[str, float]]:
        """Training loss of one batch of the data contract.

        Flow matching (openpi): x_t = t * noise + (1 - t) * a, target u = noise - a, loss =
        mean over valid steps and features of (v_theta(x_t, t) - u)^2, in normalised units.
        Plus ``transition_loss_weight`` * the s_t loss (KL for "bce", or MSE) and
        ``moe_aux_loss_weight`` * the cross-scale MoE load-balancing loss.

        Args:
            batch: see processor.py.
            noise: [B, H, A] optional fixed noise; time: [B] optional fixed flow time.

        Returns:
            (loss, info) with info values as Python floats.
        """
        cfg = self.config
        inputs = self.processor.prepare_inputs(batch)
        target, valid = self.processor.prepare_targets(batch)
        bsz = target.shape[0]
        if noise is None:
            noise = torch.randn_like(target)
        if time is None:
            time = self.sample_time(bsz)
        label = self.processor.transition_target(batch) if cfg.predict_transition else None
        terms = self._terms_fn(inputs, target, valid, noise, time.to(target), label)
        loss = terms["loss"]
        info: dict[str, float] = {"flow_loss": float(terms["flow_loss"].detach())}
        if "transition_loss" in terms:
            info["transition_loss"] = float(terms["transition_loss"].detach())
            info["transition_mae"] = float(terms["transition_mae"].detach())
        if "moe_aux_loss" in terms:
            info["moe_aux_loss"] = float(terms["moe_aux_loss"].detach())
        if "gates" in terms:
            mean_gates = terms["gates"].detach().mean(0)
            for name, value in zip(GATE_NAMES, mean_gates.tolist()):
                info[f"gate_{name}"] = value
        if "limoe_load" in terms:
            for i, value in enumerate(terms["limoe_load"].detach().tolist()):
                info[f"limoe_load_{i}"] = value
        info["loss"] = float(loss.detach())
        return loss, info

    def _loss_terms(self, inputs: PolicyInputs, target: Tensor, valid: Tensor, noise: Tensor, time: Tensor,
                    label: Tensor | None) -> dict[str, Tensor]:
        """The loss and its parts as tensors (no Python numbers: `compile` compiles this whole)."""
        cfg = self.config
        cond = self.model.encode(inputs, train=self.training)
        t = time[:, None, None]
        x_t = t * noise + (1.0 - t) * target
        u = noise - target
        v = self.model.velocity(x_t, time, cond).float()    # under bf16 autocast: the loss in float32
        err = (v - u).square().mean(-1)
        vw = valid.to(err.dtype)
        flow_loss = (err * vw).sum() / vw.sum().clamp_min(1.0)
        loss = flow_loss
        terms: dict[str, Tensor] = {"flow_loss": flow_loss}
        if cfg.predict_transition:
            logit = cond.transition_logit.float()
            if cfg.transition_loss == "bce":
                bce = F.binary_cross_entropy_with_logits(logit, label, reduction="none")
                p = label.clamp(1e-7, 1 - 1e-7)
                entropy = -(p * p.log() + (1 - p) * (1 - p).log())
                tr_loss = (bce - entropy).mean()
            else:
                tr_loss = F.mse_loss(torch.sigmoid(logit), label)
            loss = loss + cfg.transition_loss_weight * tr_loss
            terms["transition_loss"] = tr_loss
            terms["transition_mae"] = (torch.sigmoid(logit) - label).abs().mean()
        if cond.aux_loss is not None:
            terms["moe_aux_loss"] = cond.aux_loss
            if cfg.cross_moe and cfg.moe_aux_loss_weight > 0:
                loss = loss + cfg.moe_aux_loss_weight * cond.aux_loss
        if cond.gates is not None:
            terms["gates"] = cond.gates
        if cond.limoe_load is not None:
            terms["limoe_load"] = cond.limoe_load
        terms["loss"] = loss
        return terms

    @property
    def _terms_fn(self):
        return self.__dict__.get("_compiled_terms") or self._loss_terms

    def compile_network(self, **options: Any) -> "ForceVLA2Policy":
        """Run the training loss's network part (`_loss_terms`: encode, flow, heads) and the flow
        steps of inference through `torch.compile(..., dynamic=False, **options)`; the
        processor (tokenising, normalising) stays eager. One compile per input shape (the
        first batch takes tens of seconds to minutes on a CPU). Returns self."""
        self.__dict__["_compiled_terms"] = torch.compile(self._loss_terms, dynamic=False, **options)
        self.__dict__["_compiled_velocity"] = torch.compile(self.model.velocity, dynamic=False, **options)
        return self

    @property
    def _velocity_fn(self):
        return self.__dict__.get("_compiled_velocity") or self.model.velocity

    def _traced(self, module: nn.Module, args: tuple[Tensor, ...]) -> Any:
        """``module(*args)`` (a `PrefixVLM` or a `FlowLoop`), through its trace where one exists.

        At inference a batch-1 flow step is ~750 aten calls, ~60 of them kernels that compute (30
        tokens of width 128), so Python's dispatch, not arithmetic, sets its time; a trace replays the same aten
        operators without Python (docs/performance.md). Eager the first time a signature (the
        module's kind and layout, every argument's shape, dtype, device) is seen, which also traces
        it; the trace serves the later calls only if it gave the eager bytes exactly. Eager always
        with `traced_inference` off, under `compile_network`, or off the CPU.
        """
        if (not self.traced_inference or "_compiled_velocity" in self.__dict__
                or args[0].device.type != "cpu"):
            return module(*args)
        graphs = self.__dict__.setdefault("_graphs", {})
        key = (module.key(), _signature(args))
        if graphs.get(key) is not None:
            return graphs[key](*args)
        out = module(*args)
        if key not in graphs and len(graphs) < MAX_TRACED_GRAPHS:
            graphs[key] = trace_exactly(module, args, out)
        return out

    def _condition(self, inputs: PolicyInputs) -> Conditioning:
        """Inference's conditioning: `FlowMatchingVLA.encode` on the (traced) VLM's output."""
        vlm = PrefixVLM(self.model, inputs)
        return self.model.encode(inputs, train=False, prefix=self._traced(vlm, vlm.arguments(inputs)))

    def _integrate(self, x: Tensor, cond: Conditioning) -> Tensor:
        """The flow from t = 1 (x = noise) to t = 0: `num_inference_steps` (traced) Euler steps."""
        loop = FlowLoop(self.model, self.config.num_inference_steps, self._velocity_fn)
        return self._traced(loop, loop.arguments(x, cond))

    # --- inference ------------------------------------------------------------------------
    @torch.inference_mode()
    def predict_action_chunk(
        self, batch: Mapping[str, Any], generator: torch.Generator | None = None, noise: Tensor | None = None
    ) -> dict[str, Any]:
        """One chunk of H actions for each sample of `batch` (observation keys only).

        The conditioning is computed once; ``num_inference_steps`` Euler steps integrate the
        velocity from t = 1 (x = noise) to t = 0. Runs under `torch.inference_mode()`: the
        returned tensors are inference tensors (read or copy them; autograd cannot use them).

        Args:
            batch: observation keys of the data contract (processor.py).
            generator: torch.Generator for the initial noise (reproducible sampling).
            noise: [B, H, A] optional initial noise (overrides `generator`).

        Returns:
            dict with ``action`` [B, H, 14] in the contract's units, relative to the current
            state (dp, f in S, gripper; f = 0 for position-only variants); ``transition``
            [B] s_t in [0, 1] (zeros for variants without the head); ``gates`` dict
            visual / state / force -> [B] mean routing weight over the tokens and
            ``group_gates`` dict visual / text / state / force token group -> [B, 3] the same per
            group (NaN for variants without the cross-scale MoE); for ACP also ``acp`` [B, H, 12] =
            [ref dp (7); virtual offset p_S (3, m); stiffness (N/m); gripper (m)].
        """
        cfg = self.config
        inputs = self.processor.prepare_inputs(batch)
        cond = self._condition(inputs)
        bsz = inputs.batch_size
        shape = (bsz, cfg.chunk_size, cfg.model_action_dim)
        device = self.processor.device
        if noise is None:
            noise = torch.randn(shape, generator=generator, device=device)
        elif tuple(noise.shape) != shape:
            raise ValueError(f"noise must be {shape}, got {tuple(noise.shape)}")
        x = self._integrate(noise.to(device=device, dtype=torch.float32), cond)
        out = self.processor.postprocess_actions(x)
        out.update(self._heads(cond, bsz, device))
        return out

    @torch.inference_mode()
    def predict_transition(self, batch: Mapping[str, Any]) -> dict[str, Any]:
        """The transition head and the routing weights alone: the conditioning, no flow steps.

        The same ``transition`` and ``gates`` as `predict_action_chunk` on the same batch (both
        come from the conditioning, which draws no noise), at a fraction of its cost: the closed
        loop evaluates it at every action step between chunks.
        """
        inputs = self.processor.prepare_inputs(batch)
        cond = self._condition(inputs)
        return self._heads(cond, inputs.batch_size, self.processor.device)

    @staticmethod
    def _heads(cond: Conditioning, bsz: int, device: torch.device) -> dict[str, Any]:
        """``transition`` [B] (zeros without the head), ``gates`` {expert: [B]} and
        ``group_gates`` {TOKEN_GROUPS group: [B, 3 experts]} (NaN without the cross-scale MoE)
        from the conditioning."""
        out: dict[str, Any] = {}
        if cond.transition_logit is not None:
            out["transition"] = torch.sigmoid(cond.transition_logit)
        else:
            out["transition"] = torch.zeros(bsz, device=device)
        if cond.gates is not None:
            out["gates"] = {name: cond.gates[:, i] for i, name in enumerate(GATE_NAMES)}
            out["group_gates"] = {name: cond.group_gates[:, i] for i, name in enumerate(TOKEN_GROUPS)}
        else:
            out["gates"] = {name: torch.full((bsz,), float("nan"), device=device) for name in GATE_NAMES}
            out["group_gates"] = {name: torch.full((bsz, len(GATE_NAMES)), float("nan"), device=device)
                                  for name in TOKEN_GROUPS}
        return out

    # --- parameters and checkpoints ---------------------------------------------------------
    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def get_optim_params(self) -> list[dict[str, Any]]:
        """AdamW parameter groups: no weight decay on norms, biases, embeddings, position
        tables and the MoE's gate prior."""
        decay, no_decay = [], []
        for name, p in self.named_parameters():
            if not p.requires_grad:
                continue
            table = "embed" in name or name.endswith(("_pos", "group_prior"))
            (decay if p.ndim >= 2 and not table else no_decay).append(p)
        return [
            {"params": decay, "weight_decay": self.config.optimizer_weight_decay},
            {"params": no_decay, "weight_decay": 0.0},
        ]

    def make_optimizer(self) -> torch.optim.Optimizer:
        """AdamW with the config's lr, betas and weight decay; torch's fused kernel where the
        parameters' device has one (CPU, CUDA: one pass over all tensors, ~5x faster than the
        per-tensor loop on the CPU for this model's ~200 tensors, docs/performance.md)."""
        cfg = self.config
        fused = all(p.device.type in ("cpu", "cuda") and p.dtype.is_floating_point for p in self.parameters())
        return torch.optim.AdamW(self.get_optim_params(), lr=cfg.optimizer_lr, betas=cfg.optimizer_betas,
                                 fused=fused or None)


def build_policy(
    config: PolicyConfig | str,
    prompts: list[str] | tuple[str, ...] | None = None,
    stats: Stats | None = None,
    tokenizer: WordTokenizer | None = None,
    **overrides: Any,
) -> ForceVLA2Policy:
    """A fresh policy.

    Args:
        config: a PolicyConfig, or a variant name (then `overrides` go to `make_config`).
        prompts: every task and force prompt of the dataset (builds the tokenizer, with the
            state-bin tokens when the variant writes the state into the prompt) ...
        tokenizer: ... or an existing tokenizer.
        stats: normalisation statistics (`normalize.compute_stats`); None = fallbacks.
    """
    if isinstance(config, str):
        config = make_config(config, **overrides)
    elif overrides:
        raise ValueError("overrides are only accepted with a variant name")
    if tokenizer is None:
        if prompts is None:
            raise ValueError("pass the dataset's prompts or a tokenizer")
        bins = config.state_bins if config.state_encoding == "prompt_bins" else 0
        tokenizer = WordTokenizer.build(prompts, state_bins=bins)
    return ForceVLA2Policy(config, tokenizer, stats)


def load_pretrained(directory: str | Path, variant: str | None = None,
                    map_location: str | torch.device = "cpu") -> ForceVLA2Policy:
    """`ForceVLA2Policy.from_pretrained` as a function (its Args, Returns and Raises)."""
    return ForceVLA2Policy.from_pretrained(directory, variant=variant, map_location=map_location)
