"""Frozen configuration dataclasses and the named presets.

Every number marked (paper) comes from the Feel-WM paper's Methods and Implementation Details; the
rest is our choice and says so. Configs are static (hashable) arguments of jitted functions: derive
values through properties, shrink them in tests with ``dataclasses.replace``.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from feelwm_jax.schema import ACTION_DIM

ACTION_INPUTS = ("increments", "rates")  # ModelConfig.action_input
HEAD_POOLS = ("mean", "patches")  # ModelConfig.head_pool

# Step durations of the planner's H-step rollout: 8 steps spanning 3.4 s (paper). The planner's default
# (plan.PlannerConfig) and the training schedule that mirrors it (TrainConfig.step_schedules_s).
PLANNER_STEP_DURATIONS_S = (0.1, 0.1, 0.1, 0.1, 0.5, 0.5, 1.0, 1.0)

# The three compared models of the paper as flags of one model:
# name -> (proprio_input, physical_heads)
VARIANTS: dict[str, tuple[bool, bool]] = {
    "visual": (False, False),  # visual-only WM: no proprio input, no physical heads
    "noprop": (False, True),  # Feel-WM w/o proprio: heads kept, input dropped
    "full": (True, True),  # Feel-WM
}


@dataclass(frozen=True)
class ModelConfig:
    """The world model's architecture.

    Shapes used throughout: T context frames, N patch tokens per frame, E encoder token dim,
    D model width, W proprio window samples, C proprio channels, P physical target channels,
    H rollout horizon.
    """

    context_frames: int = 4  # T = k + 1 (paper: k = 3)
    horizon: int = 8  # H (paper)
    num_tokens: int = 256  # N, DINOv2 ViT-B/14 at 224 px (paper)
    token_dim: int = 768  # E (paper)
    width: int = 768  # D, model width (ours: equal to E, as DINO-WM's predictor)
    depth: int = 6  # transformer layers (paper)
    num_heads: int = 8  # (paper)
    mlp_ratio: int = 4  # (paper)
    dropout: float = 0.1  # (paper)
    proprio_window: int = 50  # W samples over 0.5 s at 100 Hz (paper)
    proprio_channels: int = 21  # C: IMU accel 3, gyro 3, body vel 3, rpy 3, wheel speed 4, torque 4, v_g 1
    proprio_embed_dim: int = 128  # (paper)
    # 1-D CNN of the proprio encoder: (out_channels, kernel, stride) per layer (ours).
    proprio_conv: tuple[tuple[int, int, int], ...] = ((32, 5, 2), (64, 5, 2), (128, 3, 2))
    film_hidden: int = 256  # hidden width of the FiLM conditioning MLP (ours)
    head_hidden: int = 256  # hidden width of the pooled proprio / risk heads (ours)
    num_targets: int = 4  # P: roughness, angular instability, slip, slope (legged robot: 5)
    proprio_input: bool = True  # variant flag: condition on the proprio window
    physical_heads: bool = True  # variant flag: predict proprio features and failure risk
    # How the physical heads couple to the trunk. "joint" (the paper): they pool h_t and their losses train
    # the whole model. "probe" (ours, the default): they read stop_gradient(pool(h_t)) and the current
    # frame's proprio embedding, so the physical losses train the heads and the proprio encoder but not
    # the visual pathway. Measured on the synthetic source (README, "Physical heads"): with "joint" the
    # full model's visual loss is 2.6x the w/o-proprio model's and shuffling its actions costs only 1.4x.
    head_coupling: str = "probe"
    # What the physical heads read of h_t: "mean" (the paper: the mean over patches, "what the robot will
    # undergo is a property of the whole view") or "patches" (ours: every patch, layer-normed and
    # concatenated, so the heads also see where in the view a thing is, e.g. a rock dead ahead or beside).
    head_pool: str = "mean"
    # The visual head predicts the next frame's tokens (False, the paper) or their change from the current
    # frame's (True, ours, the default: next = current + head). On the synthetic source (eval.fidelity, tiny,
    # 300 steps) the direct head predicted the first 0.1 s step 3.1x worse than copying the current frame;
    # the residual head 0.38x, and the full model's held-out visual loss fell 0.099 -> 0.065 (README).
    residual_tokens: bool = True
    # What FiLM reads of each action (dx, dy, dpsi, dt): "increments" as they are, or "rates" (dx/dt, dy/dt,
    # dpsi/dt, dt; the paper rescales increments "to preserve their rates"). Increments of a 0.1 s step are
    # ~0.05 (m, rad) against an O(1) proprio embedding in the same FiLM input.
    action_input: str = "increments"
    # Also condition every transformer block on each frame's action (ours, the default; False = the paper's
    # FiLM of the input tokens only): an action embedding shifts and scales both layer norms of each block for
    # that frame's tokens (adaLN, zero-initialised, so the model starts as without it), as NWM conditions
    # every block. With the planner's step schedule below, on simulator data (README, "World-model
    # fidelity"): action-shuffle gap 2.4 -> 30 %, Feel-WM's ranking Spearman below 0.2 -> 0.56-0.84, but
    # measured against 600 steps of the paper's pathway; not yet separated from training length.
    action_blocks: bool = True
    resampler_latents: int = 0  # M > 0: perceiver resampler N -> M tokens per frame (onboard: 32)
    layer_norm_eps: float = 1e-5

    def __post_init__(self) -> None:
        if self.proprio_input and not self.physical_heads:
            raise ValueError(
                "proprio_input=True needs physical_heads=True: the rollout advances the proprio "
                "conditioning from the predicted proprio features"
            )
        if self.width % self.num_heads:
            raise ValueError(f"width {self.width} is not divisible by num_heads {self.num_heads}")
        for name in ("context_frames", "horizon", "num_tokens", "token_dim", "width", "depth"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if self.action_input not in ACTION_INPUTS:
            raise ValueError(f"action_input must be one of {ACTION_INPUTS}, got {self.action_input!r}")
        if self.head_coupling not in ("joint", "probe"):
            raise ValueError(f"head_coupling must be 'joint' or 'probe', got {self.head_coupling!r}")
        if self.head_pool not in HEAD_POOLS:
            raise ValueError(f"head_pool must be one of {HEAD_POOLS}, got {self.head_pool!r}")

    @property
    def variant(self) -> str:
        for name, flags in VARIANTS.items():
            if flags == (self.proprio_input, self.physical_heads):
                return name
        raise AssertionError("unreachable: __post_init__ rejects other flag combinations")

    def with_variant(self, name: str) -> ModelConfig:
        if name not in VARIANTS:
            raise ValueError(f"unknown variant {name!r}; choose one of {sorted(VARIANTS)}")
        proprio_input, physical_heads = VARIANTS[name]
        return dataclasses.replace(self, proprio_input=proprio_input, physical_heads=physical_heads)

    @property
    def head_dim(self) -> int:
        return self.width // self.num_heads

    @property
    def mlp_hidden(self) -> int:
        return self.width * self.mlp_ratio

    @property
    def tokens_per_frame(self) -> int:
        """Tokens per frame inside the transformer (M with the resampler, else N)."""
        return self.resampler_latents or self.num_tokens

    @property
    def head_input_dim(self) -> int:
        """Input width of the physical heads: D (x the tokens per frame with head_pool "patches"), plus the
        proprio embedding for probe heads."""
        skip = self.head_coupling == "probe" and self.proprio_input
        pooled = self.width * (self.num_tokens if self.head_pool == "patches" else 1)  # h_t is back on the N-grid
        return pooled + (self.proprio_embed_dim if skip else 0)

    @property
    def cond_dim(self) -> int:
        """FiLM conditioning input: the action, plus the proprio embedding when used."""
        return ACTION_DIM + (self.proprio_embed_dim if self.proprio_input else 0)


@dataclass(frozen=True)
class TrainConfig:
    """Objective, scheduled sampling and optimizer."""

    batch_size: int = 64  # (paper)
    epochs: int = 20  # (paper)
    warmup_epochs: float = 1.0  # (paper) then cosine decay
    learning_rate: float = 6e-4  # (paper)
    weight_decay: float = 0.05  # (paper); not applied to norms, biases and embeddings
    adam_b1: float = 0.9  # optax / torch default (ours)
    adam_b2: float = 0.999
    grad_clip_norm: float = 1.0  # global-norm clipping (ours; the paper does not say)
    # What one norm is taken over: "global" (all parameters) or "module" (each top-level parameter group:
    # film, blocks, head_risk, ...; so a spike of the rare-event risk loss does not shrink the visual
    # pathway's step).
    grad_clip_scope: str = "global"
    lambda_prop: float = 0.5  # lambda_p (paper)
    lambda_fail: float = 1.0  # lambda_c (paper)
    cosine_weight: float = 0.1  # cosine-distance weight in the visual loss (paper)
    # Per-channel weights of the proprio regression (ours: equal; () = 1 for each of the model's targets, which
    # the dataset sets: 4 wheeled, 5 legged).
    prop_channel_weights: tuple[float, ...] = ()
    physical_horizon_s: float = 1.0  # H_p: physical losses only on steps within 1 s (paper)
    # The failure loss's own horizon (ours; 0 = H_p, the paper's shared mask). The planner averages the
    # predicted risk over its whole 3.4 s rollout, whose last three steps lie beyond H_p.
    risk_horizon_s: float = 0.0
    # Action-contrast ranking loss (ours; 0 = off, the paper's objective): each sample is also rolled out under
    # future actions drawn as the planner's first CEM iteration draws them (same step durations, same teacher
    # forcing), and the recorded future must be closer, in the planner's goal distance, to the rollout under
    # the recorded actions (``losses.action_contrast_loss``). Temperature: the hinge's softness, in goal-distance
    # units. Measured (README, "Counterfactual endpoint views"): 3,000 steps at weight 1 from C7off took hill's
    # goal ranking from 0.47 (the same steps without it) to 0.07: the model tells the recorded actions from the
    # others (held-out wins 0.86 -> 0.97) by sending the others' views away from every real view. Left off.
    action_contrast_weight: float = 0.0
    action_contrast_temperature: float = 0.01
    # Counterfactual endpoint views (ours; 0 = off, the paper's objective; simulation only): a training source
    # with ``data.counterfactual`` views adds the visual loss between the model's autoregressive endpoint
    # under planner-prior actions and the rendered view at their kinematic endpoint, times this weight.
    # Measured (README, "Counterfactual endpoint views"): weight 1, 3,000 steps from C7off: hill's goal ranking
    # 0.47 -> 0.58 (image 2's states 0.19 -> 0.40) against the same steps without it; closed loop hill 35 % (the
    # control 25 %), forest 30 % (C7off 55 %). Not the default.
    counterfactual_weight: float = 0.0
    # With a risk pool in the views (``feelwm build-views --risk-candidates``): the failure head's BCE on the
    # views' hazard labels (``sim.obstacles``: the candidate's kinematic path meets a rock, trunk or log, or
    # tilts past ``--max-tilt-deg``), times this weight, on top of the recorded failures. Risk-only samples are
    # drawn half from candidates that hit, half from the others (``--risk-views-per-batch``), so the BCE is
    # unweighted. Measured (README, "Counterfactual hazard labels"): weight 1 with C7cf's views, 3,000 steps from
    # C7off: hill 35 % (C7cf) -> 0 % with contact labels only (every loop rolls over on the first slope), 15 %
    # with contacts and tilt; forest without a collision (contacts only). 0 = off, the default.
    counterfactual_risk_weight: float = 0.0
    step_durations_s: tuple[float, ...] = (0.1, 0.2, 0.5, 1.0)  # dt per sample (paper)
    # H-step duration schedules drawn like one more dt each (ours, the default; () = the paper's one dt per
    # sample): the planner's, so the model also trains on the mixed-duration windows it is asked to roll out.
    step_schedules_s: tuple[tuple[float, ...], ...] = (PLANNER_STEP_DURATIONS_S,)
    # Teacher forcing probability: tf_start until tf_hold_frac of training, then linear to
    # tf_end at tf_decay_end_frac, then tf_end (paper: 1.0, first quarter, next half, 0.5).
    tf_start: float = 1.0
    tf_end: float = 0.5
    tf_hold_frac: float = 0.25
    tf_decay_end_frac: float = 0.75
    seed: int = 0

    def __post_init__(self) -> None:
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if not 0.0 <= self.tf_hold_frac <= self.tf_decay_end_frac <= 1.0:
            raise ValueError("need 0 <= tf_hold_frac <= tf_decay_end_frac <= 1")
        if any(dt <= 0 for dt in self.step_durations_s + sum(self.step_schedules_s, ())):
            raise ValueError(f"step durations must be positive, got {self.step_durations_s} {self.step_schedules_s}")
        if self.risk_horizon_s < 0:
            raise ValueError(f"risk_horizon_s must be >= 0 (0: physical_horizon_s), got {self.risk_horizon_s}")
        if self.counterfactual_weight < 0 or self.counterfactual_risk_weight < 0:
            raise ValueError("counterfactual_weight and counterfactual_risk_weight must be >= 0, got "
                             f"{self.counterfactual_weight}, {self.counterfactual_risk_weight}")
        if self.action_contrast_weight < 0 or self.action_contrast_temperature <= 0:
            raise ValueError("action_contrast_weight must be >= 0 and action_contrast_temperature > 0, got "
                             f"{self.action_contrast_weight}, {self.action_contrast_temperature}")
        if self.grad_clip_scope not in ("global", "module"):
            raise ValueError(f"grad_clip_scope must be 'global' or 'module', got {self.grad_clip_scope!r}")


@dataclass(frozen=True)
class Config:
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    name: str = "custom"

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Config:
        # Configs stored before head_coupling / residual_tokens / action_blocks / step_schedules_s existed: the
        # paper's joint heads, direct tokens, input-only action conditioning and single-dt samples.
        legacy_model = {"head_coupling": "joint", "residual_tokens": False, "action_blocks": False}
        return cls(
            model=_dataclass_from_dict(ModelConfig, {**legacy_model, **d["model"]}),
            train=_dataclass_from_dict(TrainConfig, {"step_schedules_s": (), **d["train"]}),
            name=d.get("name", "custom"),
        )


def tupleize(value: Any) -> Any:
    """JSON turns tuples into lists; frozen configs need hashable tuples back."""
    if isinstance(value, list):
        return tuple(tupleize(v) for v in value)
    return value


def _dataclass_from_dict(cls, d: dict[str, Any]):
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields: {unknown}")
    return cls(**{k: tupleize(v) for k, v in d.items()})


def config_diff(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Lines naming every field where two configs (or their dicts) differ."""
    da = a if isinstance(a, dict) else dataclasses.asdict(a)
    db = b if isinstance(b, dict) else dataclasses.asdict(b)
    lines = []
    for key in sorted(set(da) | set(db)):
        va, vb = tupleize(da.get(key, "<missing>")), tupleize(db.get(key, "<missing>"))
        if isinstance(va, dict) and isinstance(vb, dict):
            lines += config_diff(va, vb, f"{prefix}{key}.")
        elif va != vb:
            lines.append(f"{prefix}{key}: {va!r} != {vb!r}")
    return lines


# ----------------------------------------------------------------------------------------------
# Presets: named functions, so each one reads as a diff against the paper.


def paper() -> Config:
    """The paper's model and training: DINOv2 ViT-B/14 tokens, 6 layers x 8 heads. GPU-sized."""
    return Config(model=ModelConfig(), train=TrainConfig(), name="paper")


def onboard() -> Config:
    """paper + a perceiver resampler (256 -> 32 latents per frame) for onboard planning."""
    base = paper()
    return dataclasses.replace(
        base, model=dataclasses.replace(base.model, resampler_latents=32), name="onboard"
    )


def cpu() -> Config:
    """The demo size for a 2-core CPU: the cheap encoder's 4x4 grid on 64x64 RGB-D frames."""
    model = ModelConfig(
        num_tokens=16,
        token_dim=64,
        width=128,
        depth=4,
        num_heads=4,
        proprio_embed_dim=64,
        proprio_conv=((32, 5, 2), (64, 5, 2), (64, 3, 2)),
        film_hidden=128,
        head_hidden=128,
    )
    return Config(model=model, train=TrainConfig(batch_size=32), name="cpu")


def tiny() -> Config:
    """Unit-test size: compiles in seconds, trains in seconds."""
    model = ModelConfig(
        num_tokens=4,
        token_dim=16,
        width=32,
        depth=2,
        num_heads=2,
        dropout=0.0,
        proprio_channels=4,
        proprio_embed_dim=16,
        proprio_conv=((16, 5, 2), (16, 3, 2)),
        film_hidden=32,
        head_hidden=32,
    )
    return Config(model=model, train=TrainConfig(batch_size=16, learning_rate=3e-3), name="tiny")


PRESETS = {"tiny": tiny, "cpu": cpu, "paper": paper, "onboard": onboard}


def get_preset(name: str) -> Config:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name]()


# ----------------------------------------------------------------------------------------------
# A run's config from a preset and overrides (what `feelwm train` builds, and the experiment pipeline)


class ConfigError(ValueError):
    """An override that names no field or gives a value of the wrong kind."""


def override(cfg, item: str, label: str = "override"):
    """``cfg`` (a config dataclass) with one field set from ``FIELD=VALUE`` (bool: true/false; int, float,
    str; tuples: a JSON list). ``label`` names where the item came from in the error."""
    name, sep, text = item.partition("=")
    fields = {f.name: f for f in dataclasses.fields(cfg)}
    current = getattr(cfg, name, None)
    if not sep or name not in fields:
        raise ConfigError(f"{label} {item!r}: expected FIELD=VALUE with FIELD one of {', '.join(sorted(fields))}")
    try:
        if isinstance(current, tuple):
            try:
                value = tupleize(json.loads(text))
            except json.JSONDecodeError as e:
                raise ValueError(f"{name} is a tuple: give a JSON list, e.g. {list(current) or [[0.1, 0.5]]}") from e
            if not isinstance(value, tuple):
                raise ValueError(f"{name} is a tuple: give a JSON list, got {text!r}")
        elif isinstance(current, bool):
            if text.lower() not in ("true", "false", "1", "0"):
                raise ValueError(f"{text!r} is not true or false")
            value = text.lower() in ("true", "1")
        else:
            value = type(current)(text)
        return dataclasses.replace(cfg, **{name: value})
    except ValueError as e:
        raise ConfigError(f"{label} {item!r}: {e}") from e


def build_config(preset: str, variant: str = "full", *, batch_size: int | None = None, seed: int | None = None,
                 model_overrides: Iterable[str] = (), train_overrides: Iterable[str] = (),
                 data_shape: Mapping[str, int] | None = None, model_label: str = "model",
                 train_label: str = "train") -> Config:
    """A run's Config: the preset, the variant's flags, batch size and seed, ``FIELD=VALUE`` overrides of
    ModelConfig and TrainConfig, and the data's proprio shape (``data_shape``: proprio_channels,
    proprio_window, num_targets; a dataset's is ``data.dataset.model_shape(manifest)``)."""
    cfg = get_preset(preset)
    model = cfg.model.with_variant(variant)
    train = cfg.train
    if batch_size is not None:
        train = dataclasses.replace(train, batch_size=batch_size)
    if seed is not None:
        train = dataclasses.replace(train, seed=seed)
    for item in model_overrides:
        model = override(model, item, model_label)
    for item in train_overrides:
        train = override(train, item, train_label)
    if data_shape is not None:  # the robot's sensors set the proprio window; the encoder's tokens are checked
        model = dataclasses.replace(model, **dict(data_shape))  # by the dataset source
    return dataclasses.replace(cfg, model=model, train=train)
