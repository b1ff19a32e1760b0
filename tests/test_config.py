import pytest

from pvrnn.config import ConfigError, ExperimentConfig, load_config, parse_override, with_overrides


def test_defaults_are_the_papers():
    c = ExperimentConfig().validate()
    assert c.model.association.d_units == 15 and c.model.association.z_units == 3
    assert c.model.association.tau_counts == (7, 8)
    assert [s.name for s in c.model.sensory] == ["proprioception", "exteroception"]
    assert [s.dim for s in c.model.sensory] == [3, 2]
    assert c.model.executive_z_units == 1 and c.model.pe_factor == 1.0
    assert c.train.epochs == 200_000 and c.train.networks == 10 and c.train.learning_rate == 0.001
    assert c.train.checkpoint_every == 5000
    assert (c.test.window, c.test.iterations, c.test.learning_rate, c.test.switch_step) == (10, 50, 0.09, 100)


def test_toml_file_and_overrides(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("""
[model]
pe_factor = 0.5
[model.association]
name = "association"
d_units = 20
[[model.sensory]]
name = "proprioception"
dim = 3
[[model.sensory]]
name = "exteroception"
dim = 2
[[model.sensory]]
name = "interoception"
dim = 1
d_units = 6
[train]
epochs = 10
""")
    c = load_config(path, ["train.networks=3", "model.executive_z_units=0", "test.direction=external_to_self"])
    assert c.model.pe_factor == 0.5 and c.model.association.d_units == 20
    assert [s.name for s in c.model.sensory] == ["proprioception", "exteroception", "interoception"]
    assert c.model.sensory_dim == 6
    assert c.train.epochs == 10 and c.train.networks == 3 and c.model.executive_z_units == 0
    assert c.test.direction == "external_to_self"


@pytest.mark.parametrize("text,field", [
    ("[train]\nepochz = 3\n", "train.epochz: unknown key"),
    ("[model.association]\nname='association'\nd_units = -4\n", "model.association.d_units: expected >= 1, got -4"),
    ("[train]\nnetworks = 'ten'\n", "train.networks: expected an integer"),
    ("[test]\nswitch_step = 500\n", "test.switch_step: expected within the trial"),
    ("[[model.sensory]]\nname='a'\ndim=0\n", r"model.sensory\[0\].dim"),
    ("[model\n", "not a valid TOML"),
])
def test_bad_configs_name_the_field(tmp_path, text, field):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=field) as err:
        load_config(path)
    assert "bad.toml" in str(err.value)


def test_override_errors():
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        parse_override("train.epochs")
    with pytest.raises(ConfigError, match="train.bogus: unknown key"):
        with_overrides(ExperimentConfig(), ["train.bogus=1"])
    with pytest.raises(ConfigError, match="test.infer_areas"):
        with_overrides(ExperimentConfig(), ["test.infer_areas=['nowhere']"])
