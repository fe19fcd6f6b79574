"""The bridge from a run's ml_collections config to the typed configs the code uses.

* :func:`wam_config_from` -- ``config.model`` (+ ``config.target``) -> :class:`WAMConfig` (variant + overrides);
* :func:`data_config_from` -- ``config.data`` -> :class:`DataConfig`, ``{workdir}`` substituted in its paths.
"""

from __future__ import annotations

from typing import Any

from agra_jax.config.errors import ConfigError
from agra_jax.data.config import DataConfig
from agra_jax.models.wam_config import WAMConfig, variant


def substitute_workdir(value: Any, workdir: str) -> Any:
    """``"{workdir}/stats.json"`` -> ``"<workdir>/stats.json"`` (other values unchanged)."""
    return value.replace("{workdir}", workdir) if isinstance(value, str) else value


def data_config_from(config, workdir: str) -> DataConfig:
    """The validated :class:`DataConfig` of ``config.data`` with ``{workdir}`` in its paths resolved."""
    data = config.data.to_dict()
    data["stats_path"] = substitute_workdir(data["stats_path"], workdir)
    for i, s in enumerate(data["sources"]):
        if not isinstance(s, dict):
            raise ConfigError(f"data.sources[{i}]: expected a JSON object of SourceConfig fields, got {s!r}")
    data["sources"] = [dict(s, path=substitute_workdir(s.get("path", ""), workdir)) for s in data["sources"]]
    return DataConfig.from_any(data)


def wam_config_from(config) -> WAMConfig:
    """The WAMConfig of ``config.model`` (variant + the exposed overrides)."""
    m = config.model
    base = sweep_fields(config, variant(m.variant, m.preset))
    video = base.video.replace(
        dtype=m.video_dtype,
        remat=m.video_remat,
        attention_impl=m.attention_impl,
        qk_norm_eps=m.qk_norm_eps,
        scan_unroll=m.video_scan_unroll,
    )
    action = base.action.replace(
        dtype=m.head_dtype,
        remat=m.head_remat,
        attention_impl=m.attention_impl,
        action_horizon=m.action_horizon,
        max_state_dim=m.max_state_dim,
        max_action_dim=m.max_action_dim,
        num_embodiments=m.num_embodiments,
    )
    bridge = base.bridge.replace(dtype=m.head_dtype, remat=m.head_remat, attention_impl=m.attention_impl)
    overrides: dict[str, Any] = dict(
        video=video,
        action=action,
        bridge=bridge,
        lambda_video=m.lambda_video,
        lambda_action=m.lambda_action,
        lambda_agra=m.lambda_agra,
        text_dropout=m.text_dropout,
        action_noise_repeats=m.action_noise_repeats,
    )
    if base.agra and config.target.kind in ("dinov2", "siglip") and base.target_encoder != config.target.kind:
        raise ConfigError(
            f"model.variant={m.variant!r} aligns to {base.target_encoder!r} but target.kind={config.target.kind!r}"
        )
    return base.replace(**overrides)


def sweep_fields(config, base: WAMConfig) -> WAMConfig:
    """The variant ``base`` with the sweep fields of ``config`` laid over it: ``model.agra_layers``,
    ``model.bridge_taps``, ``model.bridge_shared`` (``None``: the variant's; layer indices of the configured
    video DiT), and the stage-1 rule: ``train.stage='video_only'`` trains ``L_vid`` alone (no AGRA, no projector)
    unless ``train.video_only_agra``. Errors name the field."""
    m, t = config.model, config.train
    fields = {
        "model.agra_layers": m.get("agra_layers"),
        "model.bridge_taps": m.get("bridge_taps"),
        "model.bridge_shared": m.get("bridge_shared"),
    }
    if fields["model.agra_layers"] is not None and not base.agra:
        raise ConfigError(f"model.agra_layers={fields['model.agra_layers']}: model.variant={m.variant!r} has no AGRA")
    video_only_agra = bool(t.get("video_only_agra", False))
    if video_only_agra and t.stage != "video_only":
        raise ConfigError(f"train.video_only_agra=True applies to train.stage='video_only', not {t.stage!r}")
    if video_only_agra and not base.agra:
        raise ConfigError(f"train.video_only_agra=True: model.variant={m.variant!r} has no AGRA")
    for field, value in fields.items():
        if value is None:
            continue
        try:
            if field == "model.agra_layers":
                base = base.replace(agra_layers=tuple(int(x) for x in value))
            elif field == "model.bridge_taps":
                base = base.replace(bridge=base.bridge.replace(taps=tuple(int(x) for x in value)))
            else:
                base = base.replace(bridge=base.bridge.replace(shared=bool(value)))
        except ConfigError as e:
            raise ConfigError(f"{field}={value}: {e}") from e
    if t.stage == "video_only" and not video_only_agra:
        base = base.replace(agra=False)
    return base
