"""Typed configuration of the world action model (video DiT -> bridge -> action DiT, AGRA), its
presets (``real``, ``tiny``) and the paper's variants as config switches.

``variant(name, preset="real", **overrides)`` returns a validated :class:`WAMConfig`. Layer indices
in the variant table are the paper's (of 28 Cosmos layers); presets with a shallower video DiT map
them by ``round(l (M - 1) / 27)`` so ``tiny`` exercises the same structure.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from agra_jax.config.errors import ConfigError
from agra_jax.models.layers import ATTENTION_IMPLS, REMAT_POLICIES
from agra_jax.models.video_dit_config import VideoDiTConfig, video_dit_config

PASSES = ("action_cond", "video")
TARGET_ENCODERS = ("dinov2", "siglip")


def _fail(cls: str, field: str, why: str):
    raise ConfigError(f"{cls}.{field}: {why}")


def _replace(obj, **changes: Any):
    unknown = set(changes) - {f.name for f in dataclasses.fields(obj)}
    if unknown:
        raise ConfigError(f"{type(obj).__name__} has no field(s) {sorted(unknown)}")
    return dataclasses.replace(obj, **changes).validate()


def bridge_layers(num_video_layers: int, num_blocks: int) -> tuple[int, ...]:
    """Paper Eq. (bridge layer selection): ``l_j = round(j (M - 1) / (N - 1))``, half rounded up."""
    if num_blocks == 1:
        return (num_video_layers - 1,)
    return tuple(int(math.floor(j * (num_video_layers - 1) / (num_blocks - 1) + 0.5)) for j in range(num_blocks))


@dataclasses.dataclass(frozen=True)
class ActionDiTConfig:
    """GR00T-style flow-matching action DiT (paper appendix C: 8 blocks, 32 heads, hidden 1024,
    cross-attention width 2048). Each block: adaLN self-attention, adaLN cross-attention to its
    guidance ``G_j``, LayerNorm + GELU(tanh) feed-forward."""

    num_blocks: int = 8
    num_heads: int = 32
    head_dim: int = 32
    cross_attention_dim: int = 2048
    ff_mult: int = 4
    timestep_channels: int = 256  # diffusers Timesteps width fed to the timestep MLP
    output_dim: int = 1024  # DiT output width (GR00T ``output_dim``), input of the decoder
    state_hidden: int = 1024  # hidden width of the per-embodiment state MLP
    decoder_hidden: int = 1024  # hidden width of the per-embodiment action decoder
    max_state_dim: int = 64
    max_action_dim: int = 32
    action_horizon: int = 48  # K
    num_embodiments: int = 32
    num_future_tokens: int = 32
    max_seq_len: int = 1024  # learned position table (added to the action tokens)
    num_buckets: int = 1000  # tau discretisation fed to both sinusoids
    norm_eps: float = 1e-5
    out_norm_eps: float = 1e-6
    dtype: str = "float32"
    remat: str = "none"
    attention_impl: str = "xla"

    @property
    def hidden_size(self) -> int:
        return self.num_heads * self.head_dim

    def validate(self) -> ActionDiTConfig:
        cls = "ActionDiTConfig"
        for field in (
            "num_blocks",
            "num_heads",
            "head_dim",
            "cross_attention_dim",
            "ff_mult",
            "output_dim",
            "state_hidden",
            "decoder_hidden",
            "max_state_dim",
            "max_action_dim",
            "action_horizon",
            "num_embodiments",
            "max_seq_len",
            "num_buckets",
        ):
            if getattr(self, field) <= 0:
                _fail(cls, field, f"must be positive, got {getattr(self, field)}")
        if self.num_future_tokens < 0:
            _fail(cls, "num_future_tokens", f"must be >= 0, got {self.num_future_tokens}")
        if self.timestep_channels < 4 or self.timestep_channels % 2:
            _fail(cls, "timestep_channels", f"must be even and >= 4, got {self.timestep_channels}")
        if self.hidden_size % 2:
            _fail(cls, "head_dim", f"num_heads * head_dim = {self.hidden_size} must be even (sinusoid)")
        if self.action_horizon > self.max_seq_len:
            _fail(cls, "action_horizon", f"{self.action_horizon} exceeds max_seq_len={self.max_seq_len}")
        if self.dtype not in ("float32", "bfloat16"):
            _fail(cls, "dtype", f"must be 'float32' or 'bfloat16', got {self.dtype!r}")
        if self.remat not in REMAT_POLICIES:
            _fail(cls, "remat", f"{self.remat!r} unknown; choose one of {REMAT_POLICIES}")
        if self.attention_impl not in ATTENTION_IMPLS:
            _fail(cls, "attention_impl", f"{self.attention_impl!r}: use one of {ATTENTION_IMPLS}")
        return self

    def replace(self, **changes: Any) -> ActionDiTConfig:
        return _replace(self, **changes)


@dataclasses.dataclass(frozen=True)
class BridgeConfig:
    """``Proj_j`` = affine LayerNorm + ``num_layers`` self-attention blocks at ``width`` (GR00T's VL
    self-attention), applied to ``S`` tapped video layers (``taps``; ``None``: Eq. l_j, one per action
    block). ``S`` must divide the number of action blocks ``N``; block ``j`` reads tap ``j S // N``
    (consecutive groups: ``S = N`` one tap per block, ``S = 1`` BridgeL8's one layer for every block).
    ``shared``: one ``Proj`` for all taps; ``False``: one ``Proj_j`` per tap (the paper's notation)."""

    width: int = 2048
    num_layers: int = 4
    num_heads: int = 32
    head_dim: int = 64
    ff_mult: int = 4
    norm_eps: float = 1e-5
    taps: tuple[int, ...] | None = None  # None: Eq. l_j over the video depth
    shared: bool = True  # one Proj for all taps; False: one Proj per tap
    dtype: str = "float32"
    remat: str = "none"
    attention_impl: str = "xla"

    def validate(self) -> BridgeConfig:
        cls = "BridgeConfig"
        for field in ("width", "num_layers", "num_heads", "head_dim", "ff_mult"):
            if getattr(self, field) <= 0:
                _fail(cls, field, f"must be positive, got {getattr(self, field)}")
        if self.num_heads * self.head_dim != self.width:
            _fail(cls, "head_dim", f"num_heads * head_dim = {self.num_heads * self.head_dim} != width {self.width}")
        if self.taps is not None:
            if not self.taps:
                _fail(cls, "taps", "must name at least one video layer (None: Eq. l_j)")
            if len(set(self.taps)) != len(self.taps):
                _fail(cls, "taps", f"repeats a layer: {tuple(self.taps)}")
        if self.dtype not in ("float32", "bfloat16"):
            _fail(cls, "dtype", f"must be 'float32' or 'bfloat16', got {self.dtype!r}")
        if self.remat not in REMAT_POLICIES:
            _fail(cls, "remat", f"{self.remat!r} unknown; choose one of {REMAT_POLICIES}")
        return self

    def sources(self, num_video_layers: int, num_blocks: int) -> tuple[int, ...]:
        """The ``S`` video layers the bridge projects (its input order)."""
        return tuple(self.taps) if self.taps is not None else bridge_layers(num_video_layers, num_blocks)

    def per_tap(self, num_video_layers: int, num_blocks: int) -> bool:
        """Whether the parameters hold one ``Proj`` per tap (``shared=False`` with more than one tap)."""
        return not self.shared and len(self.sources(num_video_layers, num_blocks)) > 1

    def layers(self, num_video_layers: int, num_blocks: int) -> tuple[int, ...]:
        """Video layer feeding each action block ``j`` (length ``num_blocks``): tap ``j S // N``."""
        src = self.sources(num_video_layers, num_blocks)
        return tuple(src[j * len(src) // num_blocks] for j in range(num_blocks))

    def replace(self, **changes: Any) -> BridgeConfig:
        return _replace(self, **changes)


@dataclasses.dataclass(frozen=True)
class WAMConfig:
    """The whole policy and its objective ``L = lam_vid L_vid + lam_act L_act + lam_agra L_agra``.

    ``head_pass``: which video pass feeds the bridge/action head -- ``"action_cond"`` (separate pass at
    sigma = 1, the paper's default) or ``"video"`` (the denoising pass at the sampled sigma,
    SharedDenoisingPass). ``aligned_pass``: which pass AGRA aligns. ``freeze_backbone``: the video DiT
    gets no gradient from any term (stop_gradient on its parameters).
    """

    video: VideoDiTConfig = dataclasses.field(default_factory=VideoDiTConfig)
    action: ActionDiTConfig = dataclasses.field(default_factory=ActionDiTConfig)
    bridge: BridgeConfig = dataclasses.field(default_factory=BridgeConfig)
    lambda_video: float = 1.0
    lambda_action: float = 1.0
    lambda_agra: float = 0.01
    agra: bool = True
    agra_layers: tuple[int, ...] = (8,)
    aligned_pass: str = "action_cond"
    head_pass: str = "action_cond"
    target_encoder: str = "dinov2"
    target_dim: int = 1024  # DINOv2 ViT-L/14 (SigLIP so400m: 1152)
    projector_dim: int = 2048  # REPA projector hidden width
    agra_eps: float = 1e-8  # Eq. 7: x.y / (|x||y| + eps)
    freeze_backbone: bool = False
    num_condition_frames: int = 1  # latent frame 0 is the clean observation
    cond_frame_sigma: float | None = None  # sigma fed for condition frames; None = same as the rest
    video_shift: float = 5.0  # Cosmos shifted logit-normal
    num_train_timesteps: int = 1000
    text_dropout: float = 0.0  # probability of zeroing the text embedding in the video pass
    action_beta: tuple[float, float] = (1.5, 1.0)
    action_noise_s: float = 0.999
    # (tau, eps) draws per sample for the action loss, sharing one video pass (MAR's diffusion batch
    # multiplier): lower-variance head gradients for the price of the (small) head. 1 = paper / GR00T.
    action_noise_repeats: int = 1
    num_inference_steps: int = 4

    @property
    def bridge_layers(self) -> tuple[int, ...]:
        return self.bridge.layers(self.video.num_layers, self.action.num_blocks)

    @property
    def bridge_sources(self) -> tuple[int, ...]:
        return self.bridge.sources(self.video.num_layers, self.action.num_blocks)

    def pass_taps(self) -> dict[str, tuple[int, ...]]:
        """Layers tapped in each video pass (``"video"``, ``"action_cond"``); a missing key = pass not run.
        With ``lambda_action = 0`` the head (bridge, action DiT) is not run and taps nothing."""
        taps: dict[str, set[int]] = {}
        head = self.lambda_action > 0
        aligned = self.aligned_pass if self.agra else None
        if self.lambda_video > 0 or (head and self.head_pass == "video") or aligned == "video":
            taps["video"] = set()
        if (head and self.head_pass == "action_cond") or aligned == "action_cond":
            taps["action_cond"] = set()
        if head:
            taps[self.head_pass] |= set(self.bridge_sources)
        if self.agra:
            taps[self.aligned_pass] |= set(self.agra_layers)
        return {k: tuple(sorted(v)) for k, v in taps.items()}

    def validate(self) -> WAMConfig:
        cls = "WAMConfig"
        self.video.validate()
        self.action.validate()
        self.bridge.validate()
        m = self.video.num_layers
        if self.bridge.width != self.video.hidden_size:
            _fail(cls, "bridge.width", f"{self.bridge.width} must equal the video hidden size {self.video.hidden_size}")
        if self.action.cross_attention_dim != self.bridge.width:
            _fail(
                cls,
                "action.cross_attention_dim",
                f"{self.action.cross_attention_dim} must equal bridge.width {self.bridge.width}",
            )
        sources, n = self.bridge_sources, self.action.num_blocks
        if n % len(sources):
            _fail(cls, "bridge.taps", f"{len(sources)} taps {sources} must divide the {n} action blocks")
        bad = [x for x in sources if not 0 <= x < m]
        if bad:
            _fail(cls, "bridge.taps", f"layers {bad} out of range for video.num_layers={m}")
        if self.agra:
            if not self.agra_layers:
                _fail(cls, "agra_layers", "must name at least one layer when agra is on")
            if len(set(self.agra_layers)) != len(self.agra_layers):
                _fail(cls, "agra_layers", f"repeats a layer: {self.agra_layers}")
            bad = [x for x in self.agra_layers if not 0 <= x < m]
            if bad:
                _fail(cls, "agra_layers", f"layers {bad} out of range for video.num_layers={m}")
            if self.freeze_backbone:
                _fail(cls, "agra", "AGRA cannot shape a frozen backbone; set agra=False with freeze_backbone")
        for field in ("aligned_pass", "head_pass"):
            if getattr(self, field) not in PASSES:
                _fail(cls, field, f"{getattr(self, field)!r} unknown; choose one of {PASSES}")
        if self.target_encoder not in TARGET_ENCODERS:
            _fail(cls, "target_encoder", f"{self.target_encoder!r} unknown; choose one of {TARGET_ENCODERS}")
        for field in ("target_dim", "projector_dim", "num_inference_steps", "num_train_timesteps"):
            if getattr(self, field) <= 0:
                _fail(cls, field, f"must be positive, got {getattr(self, field)}")
        for field in ("lambda_video", "lambda_action", "lambda_agra"):
            if getattr(self, field) < 0:
                _fail(cls, field, f"must be >= 0, got {getattr(self, field)}")
        if not 1 <= self.num_condition_frames < self.video.max_size[0]:
            _fail(cls, "num_condition_frames", f"must be >= 1, got {self.num_condition_frames}")
        if not 0.0 <= self.text_dropout < 1.0:
            _fail(cls, "text_dropout", f"must be in [0, 1), got {self.text_dropout}")
        if min(self.action_beta) <= 0:
            _fail(cls, "action_beta", f"Beta parameters must be positive, got {self.action_beta}")
        if self.action_noise_repeats < 1:
            _fail(cls, "action_noise_repeats", f"must be >= 1, got {self.action_noise_repeats}")
        if not 0.0 < self.action_noise_s <= 1.0:
            _fail(cls, "action_noise_s", f"must be in (0, 1], got {self.action_noise_s}")
        if self.video_shift <= 0:
            _fail(cls, "video_shift", f"must be positive, got {self.video_shift}")
        if self.cond_frame_sigma is not None and not 0.0 <= self.cond_frame_sigma <= 1.0:
            _fail(cls, "cond_frame_sigma", f"must be in [0, 1] or None, got {self.cond_frame_sigma}")
        return self

    def replace(self, **changes: Any) -> WAMConfig:
        return _replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> WAMConfig:
        """Inverse of :meth:`to_dict` (lists from JSON become tuples)."""

        def build(klass, values):
            kwargs = {}
            for f in dataclasses.fields(klass):
                if f.name not in values:
                    continue
                v = values[f.name]
                kwargs[f.name] = tuple(v) if isinstance(v, list) else v
            unknown = set(values) - {f.name for f in dataclasses.fields(klass)}
            if unknown:
                raise ConfigError(f"{klass.__name__} has no field(s) {sorted(unknown)}")
            return klass(**kwargs)

        d = dict(d)
        sub = {
            "video": build(VideoDiTConfig, d.pop("video", {})),
            "action": build(ActionDiTConfig, d.pop("action", {})),
            "bridge": build(BridgeConfig, d.pop("bridge", {})),
        }
        return build(cls, d).replace(**sub)


def _real() -> WAMConfig:
    return WAMConfig()


def _tiny() -> WAMConfig:
    video = video_dit_config("tiny", num_layers=8)
    return WAMConfig(
        video=video,
        action=ActionDiTConfig(
            num_blocks=4,
            num_heads=2,
            head_dim=12,
            cross_attention_dim=video.hidden_size,
            timestep_channels=16,
            output_dim=20,
            state_hidden=28,
            decoder_hidden=26,
            max_state_dim=7,
            max_action_dim=6,
            action_horizon=5,
            num_embodiments=3,
            num_future_tokens=2,
            max_seq_len=16,
        ),
        bridge=BridgeConfig(width=video.hidden_size, num_layers=2, num_heads=2, head_dim=24),
        agra_layers=(2,),
        target_dim=20,
        projector_dim=36,
    )


def _toy() -> WAMConfig:
    """The CPU toy-world demo: ``tiny``'s structure at width 64 on both sides (the head is cheap next to
    the VAE; at the parity-test widths of ``tiny`` it learns too slowly for a 10-minute run)."""
    tiny = _tiny()
    video = tiny.video.replace(num_heads=4, head_dim=16)
    wide = dict(num_heads=4, head_dim=16)
    return tiny.replace(
        video=video,
        action=tiny.action.replace(
            **wide,
            cross_attention_dim=video.hidden_size,
            timestep_channels=32,
            output_dim=64,
            state_hidden=64,
            decoder_hidden=64,
            max_state_dim=8,
            max_action_dim=8,
            action_horizon=16,
            num_embodiments=2,
        ),
        bridge=tiny.bridge.replace(**wide, width=video.hidden_size),
        projector_dim=64,
    )


def _sim() -> WAMConfig:
    """RoboCasa GR1 (29-DoF state and action, padded to 64 / 32): K = 16."""
    return WAMConfig(action=ActionDiTConfig(action_horizon=16))


PRESETS = {"real": _real, "sim": _sim, "tiny": _tiny, "toy": _toy}

# Paper variants (appendix B ablations + AGRA layer / target / bridge studies), paper layer indices.
VARIANTS: dict[str, dict[str, Any]] = {
    "agra_l8": dict(agra=True, agra_layers=(8,)),
    "agra_action_cond_pass": dict(agra=True, agra_layers=(8,), aligned_pass="action_cond", head_pass="action_cond"),
    "freeze_backbone": dict(agra=False, freeze_backbone=True),
    "wam": dict(agra=False),
    "agra_l15": dict(agra=True, agra_layers=(15,)),
    "agra_l4_8_12": dict(agra=True, agra_layers=(4, 8, 12)),
    "agra_siglip_l8": dict(agra=True, agra_layers=(8,), target_encoder="siglip", target_dim=1152),
    "agra_bridge_l8": dict(agra=True, agra_layers=(8,), bridge=dict(taps=(8,))),
    "shared_denoising_pass": dict(agra=True, agra_layers=(8,), head_pass="video", aligned_pass="video"),
    "agra_video_pass": dict(agra=True, agra_layers=(8,), aligned_pass="video", head_pass="action_cond"),
}


def _scale_layer(layer: int, depth: int) -> int:
    return layer if depth == 28 else int(math.floor(layer * (depth - 1) / 27 + 0.5))


def wam_config(preset: str = "real", **overrides: Any) -> WAMConfig:
    if preset not in PRESETS:
        raise ConfigError(f"WAM preset {preset!r} unknown; choose one of {sorted(PRESETS)}")
    return PRESETS[preset]().replace(**overrides)


def variant(name: str, preset: str = "real", **overrides: Any) -> WAMConfig:
    """The paper variant ``name`` on top of ``preset``; ``overrides`` are WAMConfig fields."""
    if name not in VARIANTS:
        raise ConfigError(f"WAM variant {name!r} unknown; choose one of {sorted(VARIANTS)}")
    base = wam_config(preset)
    spec = dict(VARIANTS[name])
    depth = base.video.num_layers
    if "agra_layers" in spec:
        spec["agra_layers"] = tuple(_scale_layer(x, depth) for x in spec["agra_layers"])
    if "target_dim" in spec and preset != "real":
        spec["target_dim"] = base.target_dim + 4  # keep tiny sizes tiny but different from DINOv2's
    if "bridge" in spec:
        b = dict(spec.pop("bridge"))
        b["taps"] = tuple(_scale_layer(x, depth) for x in b["taps"])
        spec["bridge"] = base.bridge.replace(**b)
    spec.update(overrides)
    return base.replace(**spec)
