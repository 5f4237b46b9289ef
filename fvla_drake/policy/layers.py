"""Building blocks of the policy network (pure PyTorch).

Shapes: B batch, N tokens, D width. Attention masks are boolean, True = may attend, and
broadcast to [B, heads, N_query, N_key] (torch's scaled_dot_product_attention convention).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

INIT_STD = 0.02
"""Std of the normal init of embeddings and position tables (GPT-2 / ViT convention)."""


def make_norm(dim: int, eps: float, kind: str) -> nn.Module:
    """Pre-norm of width `dim`: ``"layernorm"`` or ``"rmsnorm"`` (pi0's Gemma norm).

    LayerNorm, the default, is one fused torch CPU kernel; RMSNorm is a composite of several
    (their timing and training: docs/performance.md).
    """
    if kind == "layernorm":
        return nn.LayerNorm(dim, eps=eps)
    if kind == "rmsnorm":
        return nn.RMSNorm(dim, eps=eps)
    raise ValueError(f"unknown norm kind {kind!r}")


def plain_norm(x: Tensor, eps: float, kind: str) -> Tensor:
    """The norm of `make_norm` without learnable affine parameters."""
    if kind == "layernorm":
        return F.layer_norm(x, (x.shape[-1],), eps=eps)
    return F.rms_norm(x, (x.shape[-1],), eps=eps)


def sinusoidal_embedding(t: Tensor, dim: int, min_period: float, max_period: float) -> Tensor:
    """openpi's sine-cosine embedding of a scalar per sample.

    Args:
        t: [B] flow time in [0, 1].
        dim: even embedding width.
        min_period, max_period: the shortest and longest period (openpi: 4e-3 and 4.0).

    Returns:
        [B, dim] = [sin(2 pi t / period_i); cos(2 pi t / period_i)], periods geometric.
    """
    if dim % 2:
        raise ValueError(f"sinusoidal embedding needs an even width, got {dim}")
    fraction = torch.linspace(0.0, 1.0, dim // 2, dtype=torch.float64, device=t.device)
    period = min_period * (max_period / min_period) ** fraction
    angle = t.to(torch.float64)[:, None] * (2.0 * math.pi / period)[None, :]
    return torch.cat([torch.sin(angle), torch.cos(angle)], dim=-1).to(torch.float32)


class MLP(nn.Module):
    """Linear -> GELU -> Linear. `approximate` is torch's GELU form: "tanh" (openpi's Gemma) or
    "none" (the exact erf form); `set_gelu_approximate` sets it for a whole network."""

    def __init__(self, dim: int, hidden: int, out_dim: int | None = None, approximate: str = "tanh"):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, out_dim or dim)
        self.approximate = approximate

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(F.gelu(self.fc1(x), approximate=self.approximate))


def set_gelu_approximate(module: nn.Module, approximate: str) -> None:
    """Give every GELU in `module` (`MLP`s and `nn.GELU`s) the form `approximate` ("tanh" | "none")."""
    if approximate not in ("tanh", "none"):
        raise ValueError(f"GELU approximate must be 'tanh' or 'none', got {approximate!r}")
    for m in module.modules():
        if isinstance(m, (MLP, nn.GELU)):
            m.approximate = approximate


class SelfAttention(nn.Module):
    """Multi-head self-attention with a fused QKV projection."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, x: Tensor, mask: Tensor | None = None) -> Tensor:
        b, n, d = x.shape
        q, k, v = self.qkv(x).view(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.out(y.transpose(1, 2).reshape(b, n, d))


class CrossAttention(nn.Module):
    """Multi-head attention of query tokens onto a context; K/V can be computed once."""

    def __init__(self, dim: int, heads: int, context_dim: int | None = None):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(context_dim or dim, 2 * dim)
        self.out = nn.Linear(dim, dim)

    def project_kv(self, context: Tensor) -> tuple[Tensor, Tensor]:
        """K, V [B, heads, N_ctx, D / heads] of `context` [B, N_ctx, D_ctx]."""
        b, n, _ = context.shape
        d = self.q.out_features
        k, v = self.kv(context).view(b, n, 2, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        return k, v

    def forward(self, x: Tensor, kv: tuple[Tensor, Tensor], mask: Tensor | None = None) -> Tensor:
        b, n, d = x.shape
        q = self.q(x).view(b, n, self.heads, d // self.heads).transpose(1, 2)
        y = F.scaled_dot_product_attention(q, kv[0], kv[1], attn_mask=mask)
        return self.out(y.transpose(1, 2).reshape(b, n, d))


class TransformerBlock(nn.Module):
    """Pre-norm bidirectional transformer layer (the VLM's token-to-token attention)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, eps: float, norm: str):
        super().__init__()
        self.norm1 = make_norm(dim, eps, norm)
        self.attn = SelfAttention(dim, heads)
        self.norm2 = make_norm(dim, eps, norm)
        self.mlp = MLP(dim, int(dim * mlp_ratio))

    def forward(self, x: Tensor, mask: Tensor | None = None) -> Tensor:
        x = x + self.attn(self.norm1(x), mask)
        return x + self.mlp(self.norm2(x))


class CrossAttentionBlock(nn.Module):
    """Pre-norm cross-attention + MLP: the multimodal encoder's E'_state = CrossAttn(E_state, E)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, eps: float, norm: str):
        super().__init__()
        self.norm_q = make_norm(dim, eps, norm)
        self.norm_kv = make_norm(dim, eps, norm)
        self.attn = CrossAttention(dim, heads)
        self.norm2 = make_norm(dim, eps, norm)
        self.mlp = MLP(dim, int(dim * mlp_ratio))

    def forward(self, x: Tensor, context: Tensor, mask: Tensor | None = None) -> Tensor:
        x = x + self.attn(self.norm_q(x), self.attn.project_kv(self.norm_kv(context)), mask)
        return x + self.mlp(self.norm2(x))


class AdaptiveNorm(nn.Module):
    """pi0.5's adaptive norm: normed * (1 + scale) + shift, and a gate for the residual.

    The modulation is a zero-initialised linear map of the conditioning (the flow-time
    embedding), so at initialisation the norm is a plain norm and every gated residual
    branch is closed (adaLN-Zero). With ``norm="rmsnorm"`` this is exactly pi0.5's adaptive
    RMSNorm; the default LayerNorm differs only by also removing the mean (see `make_norm`).
    """

    def __init__(self, dim: int, cond_dim: int, eps: float, norm: str):
        super().__init__()
        self.eps = eps
        self.kind = norm
        self.modulation = nn.Linear(cond_dim, 3 * dim)
        nn.init.zeros_(self.modulation.weight)
        nn.init.zeros_(self.modulation.bias)

    def forward(self, x: Tensor, cond: Tensor) -> tuple[Tensor, Tensor]:
        scale, shift, gate = self.modulation(cond)[:, None, :].chunk(3, dim=-1)
        normed = plain_norm(x, self.eps, self.kind)
        return normed * (1.0 + scale) + shift, gate


class ActionExpertBlock(nn.Module):
    """One action-expert layer: self-attention over the suffix, cross-attention onto the
    (cached) conditioning, MLP. With ``adaptive`` every norm is an `AdaptiveNorm` of the time
    embedding and every residual is gated (pi0.5); otherwise plain pre-norm (pi0)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, eps: float, norm: str, adaptive: bool):
        super().__init__()
        self.adaptive = adaptive
        if adaptive:
            self.norm1 = AdaptiveNorm(dim, dim, eps, norm)
            self.norm2 = AdaptiveNorm(dim, dim, eps, norm)
            self.norm3 = AdaptiveNorm(dim, dim, eps, norm)
        else:
            self.norm1 = make_norm(dim, eps, norm)
            self.norm2 = make_norm(dim, eps, norm)
            self.norm3 = make_norm(dim, eps, norm)
        self.self_attn = SelfAttention(dim, heads)
        self.cross_attn = CrossAttention(dim, heads)
        self.mlp = MLP(dim, int(dim * mlp_ratio))

    def _norm(self, norm: nn.Module, x: Tensor, time_cond: Tensor | None) -> tuple[Tensor, Tensor | None]:
        if self.adaptive:
            return norm(x, time_cond)
        return norm(x), None

    def forward(
        self,
        x: Tensor,
        kv: tuple[Tensor, Tensor],
        self_mask: Tensor | None,
        cond_mask: Tensor | None,
        time_cond: Tensor | None = None,
    ) -> Tensor:
        h, g = self._norm(self.norm1, x, time_cond)
        y = self.self_attn(h, self_mask)
        x = x + (y if g is None else y * g)
        h, g = self._norm(self.norm2, x, time_cond)
        y = self.cross_attn(h, kv, cond_mask)
        x = x + (y if g is None else y * g)
        h, g = self._norm(self.norm3, x, time_cond)
        y = self.mlp(h)
        return x + (y if g is None else y * g)


def conv_stack(channels: tuple[int, ...], patch: int, groups: int = 8) -> nn.Sequential:
    """The encoders' convolutions: a `patch` x `patch` stride-`patch` stem to channels[0], then
    one 3x3 stride-2 conv per further channel count, each followed by GroupNorm and GELU."""
    layers: list[nn.Module] = []
    in_ch = 3
    for i, ch in enumerate(channels):
        if i == 0:
            layers.append(nn.Conv2d(in_ch, ch, kernel_size=patch, stride=patch))
        else:
            layers.append(nn.Conv2d(in_ch, ch, kernel_size=3, stride=2, padding=1))
        layers.append(nn.GroupNorm(math.gcd(groups, ch), ch))
        layers.append(nn.GELU(approximate="tanh"))
        in_ch = ch
    return nn.Sequential(*layers)


class ConvVisionEncoder(nn.Module):
    """Small convolutional encoder whose last feature map becomes the view's tokens.

    A `patch` x `patch` stride-`patch` stem (ViT-like patchify) to channels[0], then one 3x3
    stride-2 conv per further channel count, GroupNorm + GELU after each, and a 1x1
    projection to the token width. 96 px, patch 4, channels (32, 64, 128): 24 -> 12 -> 6, a
    6 x 6 grid of 16 px patches. Input [B, 3, S, S] in [-1, 1]; output [B, grid^2, width].
    """

    def __init__(self, channels: tuple[int, ...], patch: int, width: int, groups: int = 8):
        super().__init__()
        self.features = conv_stack(channels, patch, groups)
        self.proj = nn.Conv2d(channels[-1], width, kernel_size=1)

    def forward(self, images: Tensor) -> Tensor:
        return self.readout(self.features(images))

    def readout(self, f: Tensor) -> Tensor:
        """Tokens [B, G^2, width] from the conv stack's feature map `f` [B, C, G, G] (what
        `features(images)` returns; a frozen front end's cached features)."""
        return self.proj(f).flatten(2).transpose(1, 2)


class KeypointVisionEncoder(nn.Module):
    """Convolutional encoder read out as spatial-softmax keypoints, one token per keypoint.

    The conv stack of `ConvVisionEncoder` (a `patch` x `patch` stem, then one 3x3 stride-2 conv
    per further channel count) ends in a C-channel feature map of G x G cells; a 1x1 conv gives
    K heat maps, each normalised by a softmax over the cells with a learned temperature (Levine
    et al. 2016, "End-to-end training of deep visuomotor policies"; Diffusion Policy's vision
    encoder). Keypoint k's token reads where and what: its expected image position (x_k, y_k)
    in [-1, 1] (cell centres, x to the right, y down; sub-cell precision) and its descriptor,
    the heat-weighted mean of the feature map, as ``Linear([descriptor; x; y]) -> width``. The
    view's K tokens replace its G^2 grid tokens: fewer tokens for the transformers behind it,
    and an explicit, trainable read-out of position. Input [B, 3, S, S] in [-1, 1]; output
    [B, K, width]; `keypoints(images)` returns the positions [B, K, 2] alone.
    """

    def __init__(self, channels: tuple[int, ...], patch: int, width: int, keypoints: int, groups: int = 8):
        super().__init__()
        self.features = conv_stack(channels, patch, groups)
        in_ch = channels[-1]
        self.heat = nn.Conv2d(in_ch, keypoints, kernel_size=1)
        self.log_temperature = nn.Parameter(torch.zeros(()))
        """The softmax's inverse temperature is exp(log_temperature), learned (starts at 1)."""
        self.proj = nn.Linear(in_ch + 2, width)

    def _attention(self, f: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(feature map [B, C, G*G], heat-map softmax [B, K, G*G], cell centres [G*G, 2]) of the
        conv stack's feature map `f` [B, C, G, G]."""
        g_h, g_w = f.shape[-2:]
        ys = (torch.arange(g_h, device=f.device, dtype=f.dtype) + 0.5) * (2.0 / g_h) - 1.0
        xs = (torch.arange(g_w, device=f.device, dtype=f.dtype) + 0.5) * (2.0 / g_w) - 1.0
        grid = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), dim=-1).reshape(-1, 2)   # [G*G, (x, y)]
        attn = (self.heat(f).flatten(2) * self.log_temperature.exp()).softmax(dim=-1)
        return f.flatten(2), attn, grid

    def keypoints(self, images: Tensor) -> Tensor:
        """Expected positions [B, K, (x, y)] in [-1, 1] of the K keypoints."""
        _, attn, grid = self._attention(self.features(images))
        return attn @ grid

    def forward(self, images: Tensor) -> Tensor:
        return self.readout(self.features(images))

    def readout(self, f: Tensor) -> Tensor:
        """Keypoint tokens [B, K, width] from the conv stack's feature map `f` [B, C, G, G]
        (what `features(images)` returns; a frozen front end's cached features)."""
        f, attn, grid = self._attention(f)
        desc = attn @ f.transpose(1, 2)                             # [B, K, C]
        return self.proj(torch.cat([desc, attn @ grid], dim=-1))


class CrossScaleMoE(nn.Module):
    """The cross-scale MoE of eq. 6: E_MoE = sum_m w_m * Expert_m(E_cond), m in {V, S, F}.

    Three expert MLPs (visual, state, force) and a token-wise gate on the normed tokens.
    The gate logits get a learnable prior per (token group, expert), initialised to
    ``prior`` on the matching pair (E -> visual, E'_state -> state, E_F -> force).
    With ``phase_gate`` every token's logits also get a linear term of the sample's phase, the
    mean of its normed proprioceptive tokens (E'_state, E_F: the wrench, the pose and the prompt
    clock), zero-initialised: a gate that can see free space vs contact for every token.

    With ``residual`` the output is x + that sum (a MoE layer on a residual stream).

    Gating: ``"softmax"`` (dense: w = softmax(logits)); ``"topk"`` with k = 1 (w = softmax
    probability of the arg-max expert, 0 elsewhere, as in the Switch Transformer) or k > 1
    (softmax over the k largest logits). The gate learns from the task loss only if what reads
    E_MoE keeps its scale: a norm right after it cancels a top-1 token's single weight
    (`PolicyConfig.moe_output`). Dense gating runs every
    expert on every token; top-k runs each expert only on the tokens that selected it.
    """

    num_experts = 3

    def __init__(self, dim: int, hidden: int, gating: str, top_k: int, prior: float, eps: float, norm: str,
                 phase_gate: bool = False, residual: bool = False):
        super().__init__()
        self.gating = gating
        self.residual = residual
        self.top_k = top_k
        self.norm = make_norm(dim, eps, norm)
        self.experts = nn.ModuleList([MLP(dim, hidden, dim) for _ in range(self.num_experts)])
        self.gate = nn.Linear(dim, self.num_experts)
        self.group_prior = nn.Parameter(prior * torch.eye(self.num_experts))
        # the phase: a sample's proprioceptive tokens (E'_state, E_F: force, pose, prompt clock)
        self.phase_gate = nn.Linear(dim, self.num_experts, bias=False) if phase_gate else None
        if self.phase_gate is not None:
            nn.init.zeros_(self.phase_gate.weight)      # starts as the token-only gate

    def forward(self, x: Tensor, groups: Tensor, valid: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """
        Args:
            x: [B, N, D] E_cond.
            groups: [N] long, the group (0 visual, 1 state, 2 force) of each token.
            valid: [B, N] bool, False for padding tokens.

        Returns:
            E_MoE [B, N, D]; routing weights w [B, N, 3]; the load-balancing loss (scalar).
        """
        h = self.norm(x)
        logits = self.gate(h) + self.group_prior[groups][None]
        if self.phase_gate is not None:
            w = (valid & (groups > 0)[None]).to(h.dtype)[..., None]             # [B, N, 1]
            phase = (h * w).sum(1) / w.sum(1).clamp_min(1.0)                     # [B, D]
            logits = logits + self.phase_gate(phase)[:, None, :]
        probs = logits.softmax(dim=-1)
        if self.gating == "softmax":
            weights = probs
        elif self.top_k == 1:
            weights = probs * F.one_hot(probs.argmax(dim=-1), self.num_experts).to(probs.dtype)
        else:
            top_val, top_idx = logits.topk(self.top_k, dim=-1)
            weights = torch.zeros_like(probs).scatter(-1, top_idx, top_val.softmax(dim=-1))
        if self.gating == "softmax":
            out = sum(weights[..., m : m + 1] * expert(h) for m, expert in enumerate(self.experts))
        else:
            out = dispatch_experts(h, weights, self.experts)
        if self.residual:
            out = x + out
        return out, weights, load_balancing_loss(probs, valid)


def dispatch_experts(h: Tensor, weights: Tensor, experts: nn.ModuleList) -> Tensor:
    """sum_e weights[..., e] * experts[e](h), running each expert only on its tokens.

    Args:
        h: [B, N, D] expert input; weights: [B, N, E], zero for unselected experts.

    Returns:
        [B, N, D_out]. Equal to the dense sum; an expert that no token selected still takes
        part (on no rows), so every expert keeps a (zero) gradient. Under `torch.compile` the
        dense sum itself (the row selection's shapes depend on the data, which a compiled
        graph cannot hold).
    """
    if torch.compiler.is_compiling():
        return sum(weights[..., e:e + 1] * expert(h) for e, expert in enumerate(experts))
    flat = h.reshape(-1, h.shape[-1])
    w = weights.reshape(-1, weights.shape[-1])
    out = None
    for e, expert in enumerate(experts):
        rows = torch.nonzero(w[:, e] > 0, as_tuple=True)[0]
        y = expert(flat.index_select(0, rows)) * w.index_select(0, rows)[:, e : e + 1]
        if out is None:
            out = flat.new_zeros(flat.shape[0], y.shape[-1])
        out = out.index_add(0, rows, y)
    return out.view(*h.shape[:-1], -1)


def load_balancing_loss(probs: Tensor, valid: Tensor) -> Tensor:
    """Switch Transformer auxiliary loss E * sum_e f_e * P_e over the valid tokens (1 = balanced).

    f_e is the fraction of tokens whose arg-max expert is e, P_e the mean router probability.
    """
    n_exp = probs.shape[-1]
    w = valid.to(probs.dtype)[..., None]
    count = w.sum().clamp_min(1.0)
    frac = (F.one_hot(probs.argmax(-1), n_exp).to(probs.dtype) * w).sum((0, 1)) / count
    mean_prob = (probs * w).sum((0, 1)) / count
    return n_exp * (frac * mean_prob).sum()


class ForceVLAFusion(nn.Module):
    """ForceVLA's force fusion after the VLM (its "LIMoE").

    One force token Linear(6 -> D) is appended to the VLM outputs; a pre-norm self-attention
    block runs over [E; force token]; then a top-k MoE of ``num_experts`` MLPs with a
    residual (router jitter: multiplicative uniform noise on the router input in training;
    capacity: at most ceil(capacity_factor * k * N / experts) tokens per expert and sample,
    the overflow keeps only its residual); then a projection to the action-expert width. The
    last H tokens are returned, to be ADDED to the action expert's outputs.
    """

    def __init__(
        self,
        dim: int,
        heads: int,
        mlp_ratio: float,
        eps: float,
        norm: str,
        force_dim: int,
        out_dim: int,
        num_experts: int,
        top_k: int,
        jitter: float,
        capacity_factor: float,
    ):
        super().__init__()
        self.top_k = top_k
        self.jitter = jitter
        self.capacity_factor = capacity_factor
        self.force_token = nn.Linear(force_dim, dim)
        self.norm1 = make_norm(dim, eps, norm)
        self.attn = SelfAttention(dim, heads)
        self.norm2 = make_norm(dim, eps, norm)
        self.router = nn.Linear(dim, num_experts)
        self.experts = nn.ModuleList([MLP(dim, int(dim * mlp_ratio)) for _ in range(num_experts)])
        self.out_norm = make_norm(dim, eps, norm)
        self.proj = nn.Linear(dim, out_dim)

    def forward(
        self, E: Tensor, valid: Tensor, force: Tensor, horizon: int, train: bool
    ) -> tuple[Tensor, Tensor, Tensor]:
        """
        Args:
            E: [B, N, D] VLM outputs; valid: [B, N] bool; force: [B, 6] normalised wrench.
            horizon: H, how many trailing tokens to return.
            train: apply the router jitter.

        Returns:
            [B, H, out_dim] to add to the action expert outputs; the expert load [E]
            (fraction of valid tokens per expert); the load-balancing loss (logged).
        """
        x = torch.cat([E, self.force_token(force)[:, None, :]], dim=1)
        valid = torch.cat([valid, torch.ones_like(valid[:, :1])], dim=1)
        x = x + self.attn(self.norm1(x), valid[:, None, None, :])
        h = self.norm2(x)
        router_in = h
        if train and self.jitter > 0:
            router_in = h * torch.empty_like(h).uniform_(1.0 - self.jitter, 1.0 + self.jitter)
        probs = self.router(router_in).softmax(dim=-1)
        n_exp = probs.shape[-1]
        top_val, top_idx = probs.topk(self.top_k, dim=-1)
        if self.top_k > 1:
            top_val = top_val / top_val.sum(-1, keepdim=True)
        weights = torch.zeros_like(probs).scatter(-1, top_idx, top_val)
        chosen = (weights > 0).to(probs.dtype)
        capacity = math.ceil(self.capacity_factor * self.top_k * x.shape[1] / n_exp)
        position = torch.cumsum(chosen, dim=1) * chosen
        weights = weights * (position <= capacity).to(probs.dtype)
        y = x + dispatch_experts(h, weights, self.experts)
        out = self.proj(self.out_norm(y[:, -horizon:]))
        w = valid.to(probs.dtype)[..., None]
        load = (chosen * w).sum((0, 1)) / w.sum().clamp_min(1.0)
        return out, load, load_balancing_loss(probs, valid)
