"""Configuration of the policy and the ONE table of its variants (paper tables 1-4, appendix C).

`PolicyConfig` holds every number of the model with its unit and reason. A variant is a name
in `VARIANTS` that sets the *pathway* fields (which inputs exist and where they enter); sizes,
optimiser and flow settings are shared. `make_config("pi0", vlm_width=64)` returns a
validated config. `variant_table_markdown()` renders the table that docs/policy.md shows (a
test keeps the two identical).

Pathway fields, in the words of the paper (section 3):

- ``use_force_prompt``: the force prompt T_f is tokenised after the task prompt T_t (eq. 1,
  Z_l = g([T_t; T_f])). Variants with it also predict the transition indicator s_t.
- ``state_encoding``: where the proprioceptive state enters.
  ``"suffix_token"``: pi0's linear state token, first token of the action expert's sequence;
  ``"prompt_bins"``: pi0.5's 256-bin discretisation written as tokens into the prompt;
  ``"multimodal_encoder"``: ForceVLA2's E_P = phi_P(p) (eq. 2) with the cross-attention
  E'_state = CrossAttn(E_state, E) (eq. 4).
- ``force_in_state_vector``: the wrench is concatenated to the state vector before the state
  token (pi0 w/ F; ForceVLA, whose wrench rides inside the state vector).
- ``vlm_force_tokens``: force tokens appended to the VLM input E_in. 0: none; 1: one token
  phi_F(f_raw) of the current wrench (force injected into the VLM pathway, appendix C);
  n > 1: the last n samples of the wrench history (ACP), needs ``observation.force_history``.
- ``force_in_encoder_state``: E_state = [E_P; E_F] (eq. 3, "fusion with the state") instead
  of E_state = [E_P].
- ``cond_tokens``: which token groups form E_cond (eq. 5): ``"visual"`` = E (the VLM output,
  images and prompts), ``"state"`` = E'_state, ``"force"`` = the bypass token E_F. The paper's
  full model uses all three; table 3's "MoE input visual only" drops ``"force"``.
- ``cross_moe``: the cross-scale MoE over E_cond (eq. 6). Without it E_cond goes straight to
  the flow head's projection (ablation FP+ME).
- ``force_fusion``: ``"limoe"`` is ForceVLA's fusion: one force token after the VLM, a
  self-attention block and a 4-expert top-1 MoE with residual, whose last H outputs are ADDED
  to the action expert's outputs before the action projection.
- ``prompt_time_input``: the time since the current force prompt started (the supervisor's
  own clock, which a real controller has) is appended to the state vector, one feature per
  entry of ``prompt_time_scales_s``. Without it a subtask that ends after holding a force for a
  while (press_bottle's press-and-hold) has no observable end: the force history covers 0.1 s.
  Our addition to the paper's inputs, for the variants that read the force prompt.
- ``time_conditioning``: ``"mlp"`` (pi0: the flow time embedding is concatenated to each
  action token and mixed by an MLP) or ``"adarms"`` (pi0.5: adaptive RMSNorm with gated
  residuals in every action-expert layer).
- ``action_space``: ``"hybrid"`` = [dp (7); f (6); gripper (1)] (eq. 9 plus our gripper);
  ``"position"`` = [dp (7); gripper (1)]: the force dims are neither modelled nor in the loss and
  are returned as zeros; ``"acp"`` = ACP's [reference dp (7); virtual-target offset in S (3, m);
  stiffness (1, N/m); gripper (1, m)].
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Any, Literal

from fvla_drake.config import ACTION_DIM, CAMERA_NAMES, CHUNK_SIZE, FORCE_DIM, RATES, STATE_DIM

CONFIG_FORMAT_VERSION = 1
"""Version of config.json / the checkpoint layout; bump when a field changes meaning."""

DEFAULT_VARIANT = "forcevla2"

COND_GROUPS: tuple[str, ...] = ("visual", "state", "force")
TOKEN_GROUPS: tuple[str, ...] = ("visual", "text", "state", "force")
"""The conditioning's token groups that routing is reported for: the image tokens of E, its text
tokens, E'_state, and the force tokens (the E_F bypass token, VLM force tokens)."""
"""Token groups that may form E_cond, and the names of the three cross-scale MoE experts."""

# Action layout of the data contract (docs/conventions.md): [dp (7); f (6); gripper (1)].
ACTION_DP = slice(0, 7)
ACTION_FORCE = slice(7, 13)
ACTION_GRIPPER = 13
POSITION_ACTION_INDICES: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6, 13)
"""Action features that position-only policies (pi0, pi0.5, pi0 w/ F, ForceVLA) model."""
ACP_ACTION_DIM = 12
"""ACP's target: [reference dp (7); virtual-target offset p_S (3, m); stiffness (1, N/m);
gripper (1, m)]."""

# Pathway fields: the ones that the variant table sets. Everything else is a shared size or
# training setting that any variant may override.
PATHWAY_FIELDS: tuple[str, ...] = (
    "use_force_prompt",
    "state_encoding",
    "force_in_state_vector",
    "vlm_force_tokens",
    "force_in_encoder_state",
    "cond_tokens",
    "cross_moe",
    "force_fusion",
    "time_conditioning",
    "action_space",
    "predict_transition",
    "prompt_time_input",
    "state_norm",
    "force_norm",
    "action_norm",
)


@dataclass
class PolicyConfig:
    """Every setting of the policy. Build one with `make_config(variant, **overrides)`."""

    variant: str = DEFAULT_VARIANT
    """Name of the row of `VARIANTS` this config was made from (stored in the checkpoint)."""

    # --- the data contract (fvla_drake/config.py, docs/conventions.md) -------------------
    camera_names: tuple[str, ...] = CAMERA_NAMES
    cameras: dict[str, list[dict[str, Any]]] | None = None
    """The cameras of the dataset trained on (its info.json's `fvla_cameras`: per task, the
    `dataclasses.asdict` of each CameraConfig); None: benchmark v1's (`fvla_drake.config.v1_cameras`).
    The closed loop runs the station with these cameras (`policy_runtime.LoadedPolicy.cameras`)."""
    image_size: int = 96
    """Square input resolution, px (conventions.md: the policy's resolution). Other sizes are
    resized bilinearly by the processor."""
    state_dim: int = STATE_DIM
    force_dim: int = FORCE_DIM
    action_dim: int = ACTION_DIM
    chunk_size: int = CHUNK_SIZE
    """Action horizon H, steps of 1 / RATES.frame_hz s (appendix C: chunk size 30)."""
    force_history_len: int = RATES.force_samples_per_frame
    """Samples in observation.force_history (300 Hz over the last 0.1 s = 30)."""

    # --- text ----------------------------------------------------------------------------
    max_text_tokens: int = 32
    """Length every prompt is padded (or truncated) to: [task; SEP; force prompt; SEP; state
    bins]. Fixed so that a sample's output never depends on the other prompts in its batch
    (ForceVLA's fusion reads the last H tokens of the sequence)."""
    vocab_size: int = 0
    """Set from the tokenizer when the policy is built (0 = not yet known)."""
    state_bins: int = 256
    """pi0.5: the normalised state is cut into this many equal bins of [-1, 1]."""

    # --- pathways: set by the variant table -----------------------------------------------
    use_force_prompt: bool = True
    state_encoding: Literal["suffix_token", "prompt_bins", "multimodal_encoder"] = (
        "multimodal_encoder"
    )
    force_in_state_vector: bool = False
    vlm_force_tokens: int = 0
    force_in_encoder_state: bool = True
    cond_tokens: tuple[str, ...] = COND_GROUPS
    cross_moe: bool = True
    force_fusion: Literal["none", "limoe"] = "none"
    time_conditioning: Literal["mlp", "adarms"] = "mlp"
    action_space: Literal["hybrid", "position", "acp"] = "hybrid"
    predict_transition: bool = True
    prompt_time_input: bool = True
    prompt_time_scales_s: tuple[float, ...] = (4.0, 20.0)
    """Time since the force prompt started, t_p (s), enters as one feature per scale T:
    2 min(t_p / T, 1) - 1 in [-1, 1]. 4 s resolves holds and short contact subtasks (median
    subtask 1.3-6 s in the dataset), 20 s the long wipe (clean_board: 12-17 s)."""

    # --- sizes (chosen with benchmarks/policy_speed.py for 2 CPU cores) -------------------
    vision_channels: tuple[int, ...] = (32, 64, 128)
    """Conv encoder: a 4x4/4 patchify stem to channels[0], then one 3x3/2 conv per further
    entry. 96 px -> 24 -> 12 -> 6: a 6 x 6 grid of tokens per view (16 px patches)."""
    vision_stem_patch: int = 4
    vision_readout: Literal["grid", "keypoints"] = "grid"
    """How a view's feature map becomes tokens: ``"grid"``, one token per cell (96 px, channels
    (32, 64, 128): 36 per view); ``"keypoints"``, `vision_keypoints` spatial-softmax keypoints,
    each a token of its position and descriptor (`layers.KeypointVisionEncoder`)."""
    vision_keypoints: int = 16
    """Keypoints (= tokens) per view with ``vision_readout="keypoints"``."""
    vision_frozen: bool = False
    """Keep the conv encoder's weights fixed in training (a front end pretrained with
    `fvla_drake.policy.pretrain`, loaded by `fvla_drake.train --vision-init`); with the keypoint
    read-out its conv stack, while the heat maps and the token projection train."""
    vlm_width: int = 128
    """D_model of the VLM expert and of the multimodal encoder / MoE tokens."""
    vlm_depth: int = 4
    vlm_heads: int = 4
    expert_width: int = 128
    """Width of the action expert (the flow-matching head)."""
    expert_depth: int = 4
    expert_heads: int = 4
    mlp_ratio: float = 3.0
    """Hidden width of every transformer MLP, in multiples of its width (3 instead of the
    usual 4 keeps the training step under 0.4 s: the MLPs' activations dominate on a CPU)."""
    encoder_depth: int = 1
    """Cross-attention layers of the multimodal encoder (eq. 4)."""
    norm_type: Literal["layernorm", "rmsnorm"] = "layernorm"
    """Kind of every pre-norm (and of pi0.5's adaptive norm). openpi's Gemma uses RMSNorm;
    LayerNorm is the default because torch fuses it on the CPU (layers.make_norm)."""
    norm_eps: float = 1e-6
    gelu_approximate: Literal["tanh", "none"] = "none"
    """Form of every GELU: ``"none"``, the exact erf form (the default: torch's CPU backward of
    the tanh form is several times slower, docs/performance.md), or ``"tanh"`` (openpi's Gemma;
    checkpoints before this field)."""

    # --- cross-scale MoE (eq. 6) --------------------------------------------------------
    moe_gating: Literal["softmax", "topk"] = "topk"
    """``"topk"``: sparse, "activates the most relevant expert for each token" (section 3.2.2);
    ``"softmax"``: dense mixture of all three."""
    moe_top_k: int = 1
    """Experts per token for ``"topk"``. k = 1 keeps the softmax probability as the weight
    (Switch Transformer); k > 1 renormalises the selected ones. The gate learns from the task
    loss only with ``moe_output="weighted_sum"``."""
    moe_output: Literal["weighted_sum", "normed"] = "weighted_sum"
    """What reaches the action expert from the MoE. ``"weighted_sum"``: eq. 6 as written,
    sum_m w_m Expert_m(E_cond), then a linear projection, so the weights w scale what the
    action expert attends to and the task loss trains the gate. ``"normed"`` (checkpoints
    before this field): a LayerNorm before the projection, which cancels a top-1 token's single
    weight, so the gate learns from the balance loss only."""
    moe_hidden_mult: float = 2.0
    """Hidden width of each expert MLP, in multiples of vlm_width ("lightweight MLP")."""
    moe_phase_gate: bool = False
    """Let the gate of every token also read the sample's phase (the mean of its proprioceptive
    tokens: wrench, pose, prompt clock): the paper's MoE "determines the dominant modality at
    each phase"; False: each token's gate reads that token only."""
    moe_residual: bool = False
    """Add the MoE's input back to its output, E_MoE = E_cond + sum_m w_m Expert_m(E_cond), as the
    MoE layers of the Switch Transformer and ForceVLA's LIMoE sit on a residual stream; False: eq. 6
    as written, where every conditioning token reaches the action expert only through its expert's
    MLP, scaled by its routing weight."""
    moe_modality_prior: float = 1.0
    """Initial gate-logit bonus of the expert that matches a token's group (E -> visual,
    E'_state -> state, E_F -> force); learnable. It is what makes the three experts
    modality-specific from the start; 0 gives a purely content-based gate."""
    moe_aux_loss_weight: float = 0.0
    """Weight of the Switch load-balancing loss (computed and logged as ``moe_aux_loss`` either
    way). 0, as in the paper, which names no balance term: chosen on development data
    (`benchmarks/moe_choice.py`, results/moe_choice, docs/policy.md "The MoE's settings"); with
    eq. 6 as written the task loss trains the gate, and the term's pull towards equal use over
    all tokens (~97 % of them visual or text) raised the development flow loss. Checkpoints
    before the choice were trained with 0.01 and keep it in their config."""

    # --- ForceVLA's LIMoE fusion ----------------------------------------------------------
    limoe_num_experts: int = 4
    limoe_top_k: int = 1
    limoe_router_jitter: float = 0.01
    """Multiplicative uniform noise on the router input during training (ForceVLA: 0.01)."""
    limoe_capacity_factor: float = 1.0
    """Tokens per expert = ceil(factor * tokens / experts); the overflow keeps its residual."""

    # --- flow matching (openpi's convention) --------------------------------------------
    num_inference_steps: int = 10
    """Euler steps from t = 1 (noise) to t = 0 (data)."""
    time_beta_alpha: float = 1.5
    time_beta_beta: float = 1.0
    time_scale: float = 0.999
    time_offset: float = 0.001
    """Training time t = Beta(alpha, beta) * time_scale + time_offset (openpi)."""
    time_min_period: float = 4e-3
    time_max_period: float = 4.0
    """Periods of the sinusoidal flow-time embedding (openpi)."""

    # --- transition indicator s_t (section 3.2.2) ---------------------------------------
    transition_loss: Literal["bce", "mse"] = "bce"
    """``"bce"`` is reported as KL(label || prediction) = BCE - H(label): same gradient, zero
    at a perfect fit."""
    transition_loss_weight: float = 1.0
    transition_head_input: Literal["pooled", "pooled_and_tokens"] = "pooled_and_tokens"
    """What the s_t head reads. ``"pooled"``: the mean of the conditioning tokens (after the MoE).
    ``"pooled_and_tokens"``: that mean and, concatenated, the variant's proprioceptive tokens as the
    multimodal encoder outputs them before the MoE (E'_state, and the E_F bypass where E_cond has
    it; pi0's state token for suffix-token variants). The mean alone dilutes the few tokens that
    carry the wrench and the prompt clock among ~140, mostly image patches (why the default reads
    both: docs/policy.md, "Design choices")."""

    # --- normalisation (see normalize.py) -----------------------------------------------
    state_norm: Literal["identity", "zscore", "quantile"] = "zscore"
    force_norm: Literal["identity", "zscore", "quantile", "scale"] = "scale"
    """``"scale"``: divide by FORCE_SCALE (100 N / 15 Nm, the paper's)."""
    action_norm: Literal["identity", "zscore", "quantile"] = "zscore"
    min_norm_spread: float = 1e-4
    """A feature whose std (or q99 - q01) is below this is only shifted, not scaled."""

    # --- ACP (anchors.md, Adaptive Compliance Policy) -----------------------------------
    acp_k_max: float = 5000.0
    """Stiffness label in free space, N/m (|f| below acp_f_low)."""
    acp_k_min: float = 200.0
    """Stiffness label in firm contact, N/m (|f| above acp_f_high)."""
    acp_f_low: float = 0.5
    acp_f_high: float = 5.0
    """Force magnitudes, N, between which the stiffness label falls linearly."""
    acp_offset_scale: float = 0.025
    """Fallback scale of the virtual-target offset, m (= acp_f_high / acp_k_min), used when the
    statistics have no ``acp_target`` entry."""

    # --- training defaults (the training loop reads them; paper appendix C, openpi) -------
    optimizer_lr: float = 3e-4
    """AdamW peak learning rate for a model trained from scratch (openpi's 2.5e-5 is for
    fine-tuning a pre-trained 3B model)."""
    optimizer_betas: tuple[float, float] = (0.9, 0.95)
    optimizer_weight_decay: float = 1e-4
    optimizer_grad_clip_norm: float = 1.0
    scheduler_warmup_steps: int = 500
    ema_decay: float = 0.99
    """Appendix C, table 5."""

    # ------------------------------------------------------------------------------------
    def __post_init__(self) -> None:
        self.camera_names = tuple(self.camera_names)
        self.vision_channels = tuple(int(c) for c in self.vision_channels)
        self.cond_tokens = tuple(self.cond_tokens)
        self.prompt_time_scales_s = tuple(float(t) for t in self.prompt_time_scales_s)
        self.optimizer_betas = tuple(float(b) for b in self.optimizer_betas)  # type: ignore[assignment]

    # --- derived quantities ---------------------------------------------------------------
    @property
    def vision_grid(self) -> int:
        """Tokens per side of each view's feature map."""
        return self.image_size // (self.vision_stem_patch * 2 ** (len(self.vision_channels) - 1))

    @property
    def vision_tokens_per_view(self) -> int:
        """Tokens each view contributes: its grid's cells, or its keypoints."""
        return self.vision_keypoints if self.vision_readout == "keypoints" else self.vision_grid**2

    @property
    def num_vision_tokens(self) -> int:
        return len(self.camera_names) * self.vision_tokens_per_view

    @property
    def uses_force_signal(self) -> bool:
        """True when the current wrench (observation.force) enters the network."""
        return (
            self.force_in_state_vector
            or self.vlm_force_tokens == 1
            or self.force_fusion != "none"
            or (
                self.state_encoding == "multimodal_encoder"
                and ((self.force_in_encoder_state and "state" in self.cond_tokens) or "force" in self.cond_tokens)
            )
        )

    @property
    def uses_force(self) -> bool:
        """True when any force measurement (current wrench or its history) is an input."""
        return self.uses_force_signal or self.uses_force_history

    @property
    def uses_force_history(self) -> bool:
        return self.vlm_force_tokens > 1

    @property
    def action_indices(self) -> tuple[int, ...]:
        """Which of the 14 contract action features the flow models (hybrid / position)."""
        if self.action_space == "hybrid":
            return tuple(range(self.action_dim))
        if self.action_space == "position":
            return POSITION_ACTION_INDICES
        return ()

    @property
    def model_action_dim(self) -> int:
        """Width of the flow's action vector."""
        return ACP_ACTION_DIM if self.action_space == "acp" else len(self.action_indices)

    @property
    def prompt_time_dim(self) -> int:
        """Features of the time since the force prompt started (0 without it)."""
        return len(self.prompt_time_scales_s) if self.prompt_time_input else 0

    @property
    def transition_head_tokens(self) -> int:
        """Encoder tokens that the s_t head reads besides the pooled conditioning."""
        if self.transition_head_input != "pooled_and_tokens" or self.state_encoding != "multimodal_encoder":
            return 0
        n = 0
        if "state" in self.cond_tokens:
            n += 2 if self.force_in_encoder_state else 1
        if "force" in self.cond_tokens:
            n += 1
        return n

    @property
    def state_input_dim(self) -> int:
        """Width of the network's state vector: [state; (wrench); (prompt-time features)]."""
        return self.state_dim + (self.force_dim if self.force_in_state_vector else 0) + self.prompt_time_dim

    # --- checks ---------------------------------------------------------------------------
    def validate(self) -> "PolicyConfig":
        """Raise ValueError on an inconsistent combination; return self."""
        errors: list[str] = []
        for name, allowed in _literal_fields().items():
            if getattr(self, name) not in allowed:
                errors.append(f"{name} must be one of {list(allowed)}, got {getattr(self, name)!r}")
        if self.variant not in VARIANTS:
            errors.append(f"unknown variant {self.variant!r}; known: {sorted(VARIANTS)}")
        down = self.vision_stem_patch * 2 ** (len(self.vision_channels) - 1)
        if self.image_size % down or self.vision_grid < 1:
            errors.append(f"image_size {self.image_size} is not a multiple of the encoder stride {down}")
        if self.vision_readout == "keypoints" and self.vision_keypoints < 1:
            errors.append(f"vision_keypoints must be >= 1 with vision_readout='keypoints', got {self.vision_keypoints}")
        for name, width, heads in (
            ("vlm", self.vlm_width, self.vlm_heads),
            ("expert", self.expert_width, self.expert_heads),
        ):
            if width % heads:
                errors.append(f"{name}_width {width} is not divisible by {name}_heads {heads}")
            if (width // max(heads, 1)) % 2:
                errors.append(f"{name} head dim {width // max(heads, 1)} must be even")
        if self.expert_width % 2:
            errors.append("expert_width must be even (sinusoidal time embedding)")
        if set(self.cond_tokens) - set(COND_GROUPS) or not self.cond_tokens:
            errors.append(f"cond_tokens {self.cond_tokens} must be a non-empty subset of {COND_GROUPS}")
        if self.state_encoding != "multimodal_encoder":
            if self.cond_tokens != ("visual",):
                errors.append("without the multimodal encoder E_cond is E alone: cond_tokens=('visual',)")
            if self.force_in_encoder_state:
                errors.append("force_in_encoder_state needs state_encoding='multimodal_encoder'")
        elif self.force_in_state_vector:
            errors.append("force_in_state_vector is for the suffix state token, not the encoder")
        if self.state_encoding == "prompt_bins" and self.state_bins < 2:
            errors.append("state_bins must be >= 2")
        if self.force_fusion == "limoe":
            if self.cross_moe:
                errors.append("force_fusion='limoe' (ForceVLA) and cross_moe exclude each other")
            if self.num_vision_tokens + self.max_text_tokens + 1 < self.chunk_size:
                errors.append("ForceVLA's fusion reads the last chunk_size tokens: prefix too short")
        if self.vlm_force_tokens < 0 or self.vlm_force_tokens > max(1, self.force_history_len):
            errors.append(f"vlm_force_tokens must be in [0, {self.force_history_len}]")
        if self.predict_transition and not self.use_force_prompt:
            errors.append("predict_transition needs use_force_prompt (s_t switches the force prompt)")
        if self.prompt_time_input:
            if not self.use_force_prompt:
                errors.append("prompt_time_input needs use_force_prompt (the time since the force prompt started)")
            if self.state_encoding == "prompt_bins" or (
                self.state_encoding == "multimodal_encoder" and "state" not in self.cond_tokens
            ):
                errors.append("prompt_time_input rides in the state vector: needs the suffix state token or "
                              "the multimodal encoder with 'state' in cond_tokens")
            if not self.prompt_time_scales_s or any(not (t > 0 and math.isfinite(t)) for t in self.prompt_time_scales_s):
                errors.append(f"prompt_time_scales_s must be positive seconds, got {self.prompt_time_scales_s}")
        if self.moe_gating == "topk" and not 1 <= self.moe_top_k <= len(COND_GROUPS):
            errors.append(f"moe_top_k must be in [1, {len(COND_GROUPS)}]")
        if not 1 <= self.limoe_top_k <= self.limoe_num_experts:
            errors.append("limoe_top_k must be in [1, limoe_num_experts]")
        if self.action_space == "acp" and not (0 < self.acp_k_min < self.acp_k_max):
            errors.append("need 0 < acp_k_min < acp_k_max")
        if self.action_space == "acp" and not (0 <= self.acp_f_low < self.acp_f_high):
            errors.append("need 0 <= acp_f_low < acp_f_high")
        if self.transition_head_input not in ("pooled", "pooled_and_tokens"):
            errors.append(f"transition_head_input must be 'pooled' or 'pooled_and_tokens', got {self.transition_head_input!r}")
        if self.norm_type not in ("layernorm", "rmsnorm"):
            errors.append(f"norm_type must be 'layernorm' or 'rmsnorm', got {self.norm_type!r}")
        if self.num_inference_steps < 1:
            errors.append("num_inference_steps must be >= 1")
        if not 0 < self.time_scale + self.time_offset <= 1 + 1e-9 or self.time_offset < 0:
            errors.append("flow time must stay in (0, 1]")
        if self.action_dim != ACTION_DIM:
            errors.append(f"action_dim must be {ACTION_DIM} (the data contract)")
        if errors:
            raise ValueError(f"invalid PolicyConfig for variant {self.variant!r}: " + "; ".join(errors))
        return self

    # --- (de)serialisation ----------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        for key, value in out.items():
            if isinstance(value, tuple):
                out[key] = list(value)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "PolicyConfig":
        """Inverse of `to_dict`; unknown or missing keys raise ValueError naming them.

        A field added after a checkpoint was written (`ADDED_FIELDS`) takes the value that
        reproduces the behaviour the checkpoint was trained with."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown config fields {unknown}")
        data = {**{k: v for k, v in ADDED_FIELDS.items() if k not in data}, **data}
        missing = sorted(names - set(data))
        if missing:
            raise ValueError(f"missing config fields {missing}")
        return cls(**data).validate()

    def pathway(self) -> dict[str, Any]:
        return {name: getattr(self, name) for name in PATHWAY_FIELDS}


def _literal_fields() -> dict[str, tuple]:
    """{field: its allowed values} for every PolicyConfig field typed as a Literal."""
    import typing
    hints = typing.get_type_hints(PolicyConfig)
    return {name: typing.get_args(t) for name, t in hints.items() if typing.get_origin(t) is Literal}


ADDED_FIELDS: dict[str, Any] = {
    "cameras": None,
    "prompt_time_input": False,
    "prompt_time_scales_s": (4.0, 20.0),
    "transition_head_input": "pooled",
    "moe_output": "normed",
    "moe_phase_gate": False,
    "moe_residual": False,
    "vision_readout": "grid",
    "gelu_approximate": "tanh",
    "vision_frozen": False,
    "vision_keypoints": 16,
}
"""Fields added after CONFIG_FORMAT_VERSION 1 was first written, with the value that an older
config.json (which lacks them) was trained with."""


@dataclass(frozen=True)
class Variant:
    """One row of the variant table."""

    name: str
    paper: str
    """Where the paper reports it."""
    summary: str
    overrides: dict[str, Any] = field(default_factory=dict)
    """Pathway fields that differ from the default (forcevla2) config."""


_POSITION_BASELINE: dict[str, Any] = dict(
    use_force_prompt=False,
    predict_transition=False,
    prompt_time_input=False,
    state_encoding="suffix_token",
    force_in_encoder_state=False,
    cond_tokens=("visual",),
    cross_moe=False,
    action_space="position",
)
_FULL: dict[str, Any] = {}
_ALL_VARIANTS: tuple[Variant, ...] = (
    Variant("forcevla2", "Tab. 1-3, App. C", "full model: FP + ME (force fused with state, E_F bypass) + CM", _FULL),
    Variant("pi0", "Tab. 1", "no force anywhere; position-only actions", dict(_POSITION_BASELINE)),
    Variant(
        "pi05",
        "Tab. 1",
        "pi0 + state as 256 prompt bins, adaptive-norm (adaRMSNorm) time conditioning, quantile norm; no force",
        dict(
            _POSITION_BASELINE,
            state_encoding="prompt_bins",
            time_conditioning="adarms",
            state_norm="quantile",
            action_norm="quantile",
        ),
    ),
    Variant(
        "pi0_f",
        "Tab. 1",
        "pi0 with the wrench concatenated to the state vector; position-only actions",
        dict(_POSITION_BASELINE, force_in_state_vector=True),
    ),
    Variant(
        "forcevla",
        "Tab. 1",
        "pi0 w/ F + one force token fused after the VLM by a 4-expert top-1 MoE, added to the "
        "action expert outputs; position-only actions",
        dict(_POSITION_BASELINE, force_in_state_vector=True, force_fusion="limoe"),
    ),
    Variant(
        "acp",
        "Tab. 1",
        "Adaptive Compliance Policy: wrench history into the VLM; predicts reference pose, "
        "virtual target and stiffness for admittance control",
        dict(_POSITION_BASELINE, vlm_force_tokens=RATES.force_samples_per_frame, action_space="acp"),
    ),
    Variant(
        "fp",
        "Tab. 2 row 2",
        "pi0 + force prompt (FP); hybrid actions and s_t; no force signal",
        dict(
            _POSITION_BASELINE,
            use_force_prompt=True,
            predict_transition=True,
            prompt_time_input=True,
            action_space="hybrid",
        ),
    ),
    Variant(
        "fp_me",
        "Tab. 2 row 3",
        "FP + multimodal encoder (ME); E_cond goes to the flow head without the MoE",
        dict(cross_moe=False),
    ),
    Variant("fp_me_cm", "Tab. 2 row 4", "FP + ME + cross-scale MoE (CM): same as forcevla2", _FULL),
    Variant(
        "moe_state",
        "Tab. 3 row 1",
        "MoE input without VM and FM: E_cond = [E'_state]",
        dict(cond_tokens=("state",)),
    ),
    Variant(
        "moe_vm",
        "Tab. 3 row 2",
        "MoE input visual modality only: E_cond = [E; E'_state] (no E_F bypass)",
        dict(cond_tokens=("visual", "state")),
    ),
    Variant("moe_vm_fm", "Tab. 3 row 3", "MoE input visual + force: E_cond = [E; E'_state; E_F] (= forcevla2)", _FULL),
    Variant(
        "inject_vlm",
        "App. C row 1",
        "force injected into the VLM pathway: E_in = [Z_v; Z_l; E_F]; E_state = [E_P]",
        dict(vlm_force_tokens=1, force_in_encoder_state=False, cond_tokens=("visual", "state")),
    ),
    Variant(
        "inject_me",
        "App. C row 2",
        "force injected into the multimodal encoder as the E_F bypass only; E_state = [E_P]",
        dict(force_in_encoder_state=False),
    ),
    Variant(
        "inject_state_fusion",
        "App. C row 3",
        "ME injection + fusion with the state: E_state = [E_P; E_F] (= forcevla2)",
        _FULL,
    ),
)

VARIANTS: dict[str, Variant] = {v.name: v for v in _ALL_VARIANTS}
"""The variant table: name -> Variant. The paper's tables: 1 = main results, 2 = FP/ME/CM
ablation, 3 = MoE input modalities; appendix C = force injection point."""


FORMER_PATHWAYS: dict[tuple[str, str], tuple[Any, ...]] = {
    ("pi0_f", "force_norm"): ("zscore",),
    ("forcevla", "force_norm"): ("zscore",),
}
"""(variant, pathway field): values the variant table held before, which a checkpoint trained
then still carries and loads with. Every variant that reads the wrench now normalises it the
same way (FORCE_SCALE), so the tables compare architectures, not scalings."""


def variant_pathway(name: str) -> dict[str, Any]:
    """The pathway fields of variant `name` (default config + its overrides)."""
    if name not in VARIANTS:
        raise ValueError(f"unknown variant {name!r}; known: {sorted(VARIANTS)}")
    base = PolicyConfig(variant=name)
    for key, value in VARIANTS[name].overrides.items():
        setattr(base, key, value)
    base.__post_init__()
    return base.pathway()


def same_network_as(name: str) -> tuple[str, ...]:
    """The other variants whose config equals `name`'s in every field but the name (e.g. the
    ablation rows that are the full model: they are one network, trained once), in table order."""
    def network(v: str) -> dict[str, Any]:
        return {k: x for k, x in make_config(v).to_dict().items() if k != "variant"}

    reference = network(name)
    return tuple(v for v in VARIANTS if v != name and network(v) == reference)


def parse_override(text: str) -> tuple[str, Any]:
    """One command-line override ``KEY=VALUE`` of a PolicyConfig field: VALUE read as JSON
    (``vision_keypoints=8``, ``vision_readout="keypoints"``, ``vision_frozen=true``), else kept
    as the string. Raises ValueError without a ``=`` or a key."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise ValueError(f"expected KEY=VALUE (VALUE in JSON, e.g. vision_keypoints=8), got {text!r}")
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return key.strip(), value


def make_config(variant: str = DEFAULT_VARIANT, **overrides: Any) -> PolicyConfig:
    """The config of `variant` with any field overridden (sizes, flow steps, ...)."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; known: {sorted(VARIANTS)}")
    unknown = sorted(set(overrides) - {f.name for f in dataclasses.fields(PolicyConfig)})
    if unknown:
        raise ValueError(f"unknown PolicyConfig fields {unknown}")
    if "variant" in overrides:
        raise ValueError("pass the variant as the first argument, not as an override")
    fields = {**VARIANTS[variant].overrides, **overrides}
    return PolicyConfig(variant=variant, **fields).validate()


def tiny_config(variant: str = DEFAULT_VARIANT, **overrides: Any) -> PolicyConfig:
    """A few-thousand-parameter config for tests and smoke runs (32 px views, width 32)."""
    small: dict[str, Any] = dict(
        image_size=32,
        vision_channels=(8, 16, 16),
        vlm_width=32,
        vlm_depth=1,
        vlm_heads=2,
        expert_width=32,
        expert_depth=1,
        expert_heads=2,
        max_text_tokens=24,
    )
    small.update(overrides)
    return make_config(variant, **small)


_NORM_ABBREV = {"zscore": "z", "quantile": "q", "scale": "FS", "identity": "id"}


def _fmt(value: Any) -> str:
    if isinstance(value, bool):
        return "yes" if value else "-"
    if isinstance(value, tuple):
        return "+".join(v[0].upper() for v in value)
    return str(value)


def variant_table_markdown() -> str:
    """The variant table as Markdown (docs/policy.md embeds exactly this)."""
    cols = [
        ("FP", "use_force_prompt"),
        ("state", "state_encoding"),
        ("f in state vec", "force_in_state_vector"),
        ("VLM f tokens", "vlm_force_tokens"),
        ("E_state has E_F", "force_in_encoder_state"),
        ("E_cond", "cond_tokens"),
        ("CM", "cross_moe"),
        ("fusion", "force_fusion"),
        ("time", "time_conditioning"),
        ("actions", "action_space"),
        ("s_t", "predict_transition"),
        ("t_p", "prompt_time_input"),
        ("norm s/f/a", None),
    ]
    header = "| variant | paper | " + " | ".join(c for c, _ in cols) + " | summary |"
    rule = "|" + "---|" * (len(cols) + 3)
    rows = [header, rule]
    for v in _ALL_VARIANTS:
        p = variant_pathway(v.name)
        norms = "/".join(_NORM_ABBREV[p[k]] for k in ("state_norm", "force_norm", "action_norm"))
        cells = [_fmt(p[key]) if key else norms for _, key in cols]
        rows.append(f"| `{v.name}` | {v.paper} | " + " | ".join(cells) + f" | {v.summary} |")
    return "\n".join(rows)


def _check_table() -> None:
    # Every variant's pathway must validate; run at import so a bad row fails loudly.
    for name in VARIANTS:
        make_config(name)
    assert math.isfinite(PolicyConfig().time_scale)


_check_table()
