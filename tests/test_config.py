import dataclasses

import pytest

from feelwm_jax import config


def test_paper_preset_carries_the_papers_values():
    cfg = config.paper()
    m, t = cfg.model, cfg.train
    assert (m.context_frames, m.horizon) == (4, 8)
    assert (m.proprio_window, m.proprio_embed_dim) == (50, 128)
    assert (m.depth, m.num_heads, m.mlp_ratio, m.dropout) == (6, 8, 4, 0.1)
    assert (m.num_tokens, m.token_dim, m.num_targets) == (256, 768, 4)
    assert t.physical_horizon_s == 1.0
    assert t.step_durations_s == (0.1, 0.2, 0.5, 1.0)
    assert (t.lambda_prop, t.lambda_fail, t.cosine_weight) == (0.5, 1.0, 0.1)
    assert (t.learning_rate, t.weight_decay, t.batch_size, t.epochs, t.warmup_epochs) == (6e-4, 0.05, 64, 20, 1.0)
    assert (t.tf_start, t.tf_end, t.tf_hold_frac, t.tf_decay_end_frac) == (1.0, 0.5, 0.25, 0.75)


def test_onboard_is_paper_plus_resampler():
    on, pa = config.onboard(), config.paper()
    assert on.model.resampler_latents == 32
    assert config.config_diff(on.model, pa.model) == ["resampler_latents: 32 != 0"]


def test_presets_registry_and_unknown_name():
    assert set(config.PRESETS) == {"tiny", "cpu", "paper", "onboard"}
    for name in config.PRESETS:
        assert config.get_preset(name).name == name
    with pytest.raises(ValueError, match="unknown preset 'huge'"):
        config.get_preset("huge")


def test_variants_are_flags_of_one_model():
    m = config.paper().model
    assert m.with_variant("visual").variant == "visual"
    assert (m.with_variant("visual").proprio_input, m.with_variant("visual").physical_heads) == (False, False)
    assert (m.with_variant("noprop").proprio_input, m.with_variant("noprop").physical_heads) == (False, True)
    assert (m.with_variant("full").proprio_input, m.with_variant("full").physical_heads) == (True, True)
    with pytest.raises(ValueError, match="unknown variant"):
        m.with_variant("proprio-only")
    with pytest.raises(ValueError, match="needs physical_heads"):
        dataclasses.replace(m, proprio_input=True, physical_heads=False)


def test_json_round_trip_and_diff():
    cfg = config.cpu()
    back = config.Config.from_dict(__import__("json").loads(cfg.to_json()))
    assert back == cfg
    other = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, width=64, depth=2))
    assert config.config_diff(cfg, other) == ["model.depth: 4 != 2", "model.width: 128 != 64"]
    # A config stored before head_coupling existed describes the paper's joint heads it was trained with.
    stored = __import__("json").loads(cfg.to_json())
    del stored["model"]["head_coupling"]
    assert config.Config.from_dict(stored).model.head_coupling == "joint"
    assert cfg.model.head_coupling == "probe"


def test_bad_values_are_rejected():
    with pytest.raises(ValueError, match="divisible"):
        config.ModelConfig(width=100, num_heads=8)
    with pytest.raises(ValueError, match="batch_size"):
        config.TrainConfig(batch_size=0)
    with pytest.raises(ValueError, match="unknown ModelConfig fields"):
        config.Config.from_dict({"model": {"widht": 3}, "train": {}})
    with pytest.raises(ValueError, match="head_coupling"):
        config.ModelConfig(head_coupling="detached")
