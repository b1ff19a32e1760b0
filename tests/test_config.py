"""The configuration: the paper's defaults, TOML/JSON loading and overrides, and
checks that run whenever a config is built (construction, dataclasses.replace,
files, --set)."""

import dataclasses
import json
import pickle
import typing

import numpy as np
import pytest

from pvrnn import config as C  # TestConfig through the module: pytest would try to collect the class
from pvrnn.arm import ArmConfig
from pvrnn.config import (
    AreaConfig,
    ConfigError,
    DataConfig,
    ExperimentConfig,
    ModelConfig,
    TrainConfig,
    choices,
    config_from_json,
    config_to_json,
    from_dict,
    load_config,
    parse_override,
    to_dict,
    with_overrides,
)


def test_defaults_are_the_papers():
    c = ExperimentConfig()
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


@pytest.mark.parametrize(
    "text,field",
    [
        ("[train]\nepochz = 3\n", "train.epochz: unknown key"),
        ("[model.association]\nname='association'\nd_units = -4\n", "model.association.d_units: expected >= 1, got -4"),
        ("[train]\nnetworks = 'ten'\n", "train.networks: expected an integer"),
        ("[test]\nswitch_step = 500\n", "test.switch_step: expected within the trial"),
        ("[[model.sensory]]\nname='a'\ndim=0\n", r"model.sensory\[0\].dim: a sensory area needs dim >= 1, got 0"),
        ("[[model.sensory]]\nname='a'\ndim=2\n[[model.sensory]]\nd_units=-1\n", r"model.sensory\[1\].name: required"),
        (
            "[[model.sensory]]\nname='a'\ndim=2\n[[model.sensory]]\nname='b'\ndim=1\nz_units=0\n",
            r"model.sensory\[1\].z_units: expected >= 1, got 0",
        ),
        ("[model.association]\ntau = [4.0, 'x']\n", r"model.association.tau\[1\]: expected a number, got 'x'"),
        ("[train]\nlearning_rate = nan\n", "train.learning_rate: expected a finite number, got nan"),
        ("[test]\ngoal = 'median'\n", "test.goal: expected one of 'sampled', 'mean', got 'median'"),
        ("[test]\nwindow = 0\n", "test.window: expected >= 1, got 0"),
        ("[model\n", "not a valid TOML"),
    ],
)
def test_bad_configs_name_the_field(tmp_path, text, field):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=field) as err:
        load_config(path)
    assert str(err.value).startswith(f"{path}: ")


def test_bad_json_config_names_the_file_and_key(tmp_path):
    data = to_dict(ExperimentConfig())
    data["test"]["executive_kl"] = "twice"
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(
        ConfigError,
        match=r"bad.json: test.executive_kl: expected one of 'once', 'every_step', "
        r"got 'twice'",
    ):
        load_config(path)
    with pytest.raises(ConfigError, match=r"^run/config.json: test.executive_kl: expected one of"):
        config_from_json(json.dumps(data), "run/config.json")


def test_override_errors_name_the_key():
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        parse_override("train.epochs")
    with pytest.raises(ConfigError, match="dotted KEY"):
        parse_override("train..epochs=3")
    with pytest.raises(ConfigError, match="train.bogus: unknown key"):
        with_overrides(ExperimentConfig(), ["train.bogus=1"])
    with pytest.raises(ConfigError, match=r"^test.window: expected >= 1, got -3$"):
        with_overrides(ExperimentConfig(), ["test.window=-3"])
    with pytest.raises(ConfigError, match=r"^test.executive_kl: expected one of 'once', 'every_step', got 'never'$"):
        load_config(overrides=["test.executive_kl=never"])
    with pytest.raises(ConfigError, match=r"^test.infer_areas\[0\]: unknown area 'nowhere'"):
        with_overrides(ExperimentConfig(), ["test.infer_areas=['nowhere']"])
    with pytest.raises(ConfigError, match=r"^test.sample: expected true/false, got 1$"):
        with_overrides(ExperimentConfig(), ["test.sample=1"])


def test_overrides_are_checked_together():
    """Values that must agree change together; load_config and with_overrides agree."""
    overrides = ["test.length=20", "test.switch_step=10", "test.window=4"]
    a = with_overrides(ExperimentConfig(), overrides)
    b = load_config(overrides=overrides)
    assert a == b and (a.test.length, a.test.switch_step, a.test.window) == (20, 10, 4)
    base = with_overrides(ExperimentConfig(), ["train.epochs=7"])
    assert load_config(overrides=["train.networks=2"], base=base) == with_overrides(base, ["train.networks=2"])


def test_replace_with_a_bad_value_raises_naming_the_field():
    config = ExperimentConfig()
    with pytest.raises(ConfigError, match=r"^test.window: expected >= 1, got -3$"):
        dataclasses.replace(config.test, window=-3)
    with pytest.raises(ConfigError, match=r"^train.beta2: expected in \[0, 1\), got 1.0$"):
        dataclasses.replace(config.train, beta2=1.0)
    with pytest.raises(ConfigError, match=r"^data.self_count: expected >= 1, got 0$"):
        DataConfig(self_count=0)
    with pytest.raises(ConfigError, match=r"^model.areas\[exteroception\].d_units: expected >= 1, got 0$"):
        dataclasses.replace(config.model.sensory[1], d_units=0)
    with pytest.raises(ConfigError, match=r"^model.sensory\[1\].dim: a sensory area needs dim >= 1, got 0$"):
        dataclasses.replace(config.model, sensory=(config.model.sensory[0], AreaConfig("touch")))
    with pytest.raises(ConfigError, match=r"^model.association.dim: the association area predicts no sensation"):
        ModelConfig(association=AreaConfig("association", dim=2))
    with pytest.raises(ConfigError, match=r"^environment.kd: expected a number, got '0.1'$"):
        ArmConfig(kd="0.1")  # type: ignore[arg-type]  # wrong on purpose
    with pytest.raises(ConfigError, match=r"^model: expected a ModelConfig .* got dict$"):
        ExperimentConfig(model={})  # type: ignore[arg-type]  # wrong on purpose


def test_a_bad_choice_lists_the_choices():
    with pytest.raises(
        ConfigError,
        match=r"^test.direction: expected one of 'self_to_external', "
        r"'external_to_self', got 'sideways'$",
    ):
        C.TestConfig(direction="sideways")  # type: ignore[arg-type]  # wrong on purpose
    with pytest.raises(ConfigError, match=r"^test.goal: expected one of 'sampled', 'mean', got 3$"):
        dataclasses.replace(C.TestConfig(), goal=3)  # type: ignore[arg-type]  # wrong on purpose


@pytest.mark.parametrize(
    "change, message",
    [
        (
            lambda c: dataclasses.replace(c, test=dataclasses.replace(c.test, window=30, length=20, switch_step=10)),
            r"^test.window: the window \(30\) is longer than the trial \(test.length = 20\)$",
        ),
        (
            lambda c: dataclasses.replace(c, environment=dataclasses.replace(c.environment, motor_area="association")),
            r"^environment.motor_area: 'association' is not a sensory area; "
            r"have \['proprioception', 'exteroception'\]$",
        ),
        (
            lambda c: dataclasses.replace(
                c, data=dataclasses.replace(c.data, test_count=2), test=dataclasses.replace(c.test, trials=3)
            ),
            r"^test.trials: 3 trials per network, but data.test_count = 2; "
            r"set test.trials=-1 \(one trial per test trajectory\) or raise data.test_count$",
        ),
        (
            lambda c: dataclasses.replace(c, data=dataclasses.replace(c.data, length=100)),
            r"^test.length: 200 steps, but the synthetic test trajectories have data.length = 100$",
        ),
        (
            lambda c: dataclasses.replace(c, test=dataclasses.replace(c.test, infer_areas=("executive", "elsewhere"))),
            r"^test.infer_areas\[1\]: unknown area 'elsewhere'",
        ),
    ],
)
def test_cross_section_checks(change, message):
    with pytest.raises(ConfigError, match=message):
        change(ExperimentConfig())


def test_cross_section_checks_depend_on_the_data_source():
    """A directory's files define the length and count, so the synthetic limits do not apply."""
    c = ExperimentConfig(data=DataConfig(source="recordings", self_count=-1, length=100), test=C.TestConfig(trials=12))
    assert c.test.trials == 12 and c.data.length == 100


def test_area_names_are_unique_and_not_the_executive():
    m = ModelConfig()
    with pytest.raises(ConfigError, match=r"^model.sensory: area names repeat"):
        dataclasses.replace(m, sensory=(m.sensory[0], m.sensory[0]))
    with pytest.raises(ConfigError, match=r"^model.sensory\[1\].name: 'executive' names the executive area"):
        dataclasses.replace(m, sensory=(m.sensory[0], dataclasses.replace(m.sensory[1], name="executive")))


def test_values_are_stored_canonically():
    """numpy numbers, ints in float fields and lists in tuple fields are stored as the
    plain Python values a config file would give (hashable, JSON-ready)."""
    t = C.TestConfig(window=np.int64(5), infer_areas=["executive"], sample=np.bool_(False))  # type: ignore[arg-type]  # wrong on purpose
    assert type(t.window) is int and type(ArmConfig(kp=1).kp) is float and t.infer_areas == ("executive",)
    assert type(t.sample) is bool
    hash(t)
    assert json.loads(json.dumps(to_dict(t)))["window"] == 5
    with pytest.raises(ConfigError, match=r"^train.epochs: expected an integer, got 10.0$"):
        TrainConfig(epochs=10.0)  # type: ignore[arg-type]  # wrong on purpose
    with pytest.raises(ConfigError, match=r"^train.networks: expected an integer, got True$"):
        TrainConfig(networks=True)


def test_round_trip_is_unchanged():
    c = load_config(
        overrides=[
            "test.length=20",
            "test.switch_step=10",
            "test.window=4",
            "test.goal=mean",
            "test.infer_areas=['executive', 'association']",
            "train.eps=1e-6",
            "model.association.tau=[3, 1.5]",
        ]
    )
    d = to_dict(c)
    assert from_dict(ExperimentConfig, d) == c
    assert config_from_json(config_to_json(c)) == c
    assert to_dict(config_from_json(config_to_json(c))) == d
    assert isinstance(d["test"]["infer_areas"], list) and isinstance(d["model"]["sensory"], list)
    assert c.model.association.tau == (3.0, 1.5)


def test_old_config_json_still_loads():
    """The JSON of checkpoints and run directories written before the environment had a
    table of its own (the arm's keys in ``test``) loads as the same config."""
    old = json.dumps(
        {
            "model": {
                "executive_z_units": 1,
                "executive_meta_prior": 0.005,
                "pe_factor": 1.0,
                "association": {
                    "name": "association",
                    "d_units": 15,
                    "z_units": 3,
                    "tau": [4.0, 2.0],
                    "meta_prior": 0.005,
                    "dim": 0,
                },
                "sensory": [
                    {
                        "name": "proprioception",
                        "d_units": 15,
                        "z_units": 1,
                        "tau": [4.0, 2.0],
                        "meta_prior": 0.005,
                        "dim": 3,
                    },
                    {
                        "name": "exteroception",
                        "d_units": 15,
                        "z_units": 1,
                        "tau": [4.0, 2.0],
                        "meta_prior": 0.005,
                        "dim": 2,
                    },
                ],
            },
            "data": {
                "source": "synthetic",
                "test_source": "",
                "self_count": 24,
                "length": 200,
                "test_count": 8,
                "seed": 0,
            },
            "train": {
                "networks": 10,
                "seed": 0,
                "epochs": 200000,
                "learning_rate": 0.001,
                "beta1": 0.9,
                "beta2": 0.999,
                "eps": 1e-08,
                "checkpoint_every": 5000,
                "chunk": 100,
            },
            "test": {
                "window": 10,
                "iterations": 50,
                "learning_rate": 0.09,
                "switch_step": 100,
                "length": 200,
                "direction": "self_to_external",
                "infer_areas": [],
                "motor_area": "proprioception",
                "object_area": "exteroception",
                "kp": 0.3,
                "ki": 0.3,
                "kd": 0.02,
                "pid_updates": 49,
                "executive_kl": "once",
                "published_quirks": False,
                "sample": True,
                "goal": "sampled",
                "compare_executive_kl": True,
                "trials": -1,
                "seed": 0,
            },
        },
        sort_keys=True,
    )
    assert config_from_json(old) == ExperimentConfig()
    # written today: the arm's keys in a table of their own, the rest as before
    written, before = json.loads(config_to_json(ExperimentConfig())), json.loads(old)
    arm = {k: before["test"].pop(k) for k in ("motor_area", "object_area", "kp", "ki", "kd", "pid_updates")}
    # and how the model is computed (model.recurrence, model.noise), at their defaults
    before["model"].update(recurrence="auto", noise="auto")
    assert written == {**before, "environment": {"kind": "arm", **arm}}


def test_choices_come_from_the_annotation():
    assert choices(C.TestConfig, "executive_kl") == ("once", "every_step")
    assert choices(C.TestConfig, "direction") == ("self_to_external", "external_to_self")
    assert choices(C.TestConfig, "goal") == typing.get_args(typing.get_type_hints(C.TestConfig)["goal"])
    with pytest.raises(ConfigError, match="TestConfig.window is not a choice field"):
        choices(C.TestConfig, "window")
    with pytest.raises(ConfigError, match="TestConfig has no field 'windows'"):
        choices(C.TestConfig, "windows")


def test_field_errors_cross_process_boundaries():
    """A check's error pickles (a Ray worker sends it back) as a ConfigError with its message."""
    with pytest.raises(ConfigError) as err:
        C.TestConfig(window=0)
    back = pickle.loads(pickle.dumps(err.value))
    assert isinstance(back, ConfigError) and str(back) == str(err.value)


def test_the_arm_keys_of_an_older_test_table_move_into_the_environment(tmp_path):
    """configs and --set of the old form keep their numbers; other environments refuse them."""
    old = tmp_path / "old.toml"
    old.write_text('[test]\nkp = 0.5\npid_updates = 20\nmotor_area = "proprioception"\nwindow = 8\n')
    config = load_config(old)
    assert isinstance(config.environment, ArmConfig)
    assert (config.environment.kp, config.environment.pid_updates, config.test.window) == (0.5, 20, 8)
    assert config.environment.ki == 0.3 and "kp" not in to_dict(config)["test"]
    moved = load_config(overrides=["test.kd=0.04"]).environment
    assert isinstance(moved, ArmConfig) and moved.kd == 0.04
    assert load_config(overrides=["environment.kd=0.04"]) == load_config(overrides=["test.kd=0.04"])
    with pytest.raises(ConfigError, match=r"^environment.kp: expected >= 0, got -1.0$"):
        load_config(overrides=["test.kp=-1.0"])
    with pytest.raises(ConfigError, match=r"test.kp: the arm's parameters belong in \[environment\]"):
        from_dict(C.ExperimentConfig, {"test": {"kp": 0.1}, "environment": {"kind": "other"}})
    with pytest.raises(ConfigError, match=r"environment.kind: unknown environment 'robot'; known: arm"):
        load_config(overrides=["environment.kind=robot"])
    with pytest.raises(ConfigError, match=r"^environment.gain: unknown key"):
        load_config(overrides=["environment.gain=2"])
