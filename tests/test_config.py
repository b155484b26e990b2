"""The config schema (learner/config.py): every bad value is named by its dotted key with what was expected,
all of them in one message; an unknown key is named with the closest known one; the model's options are
checked against the chosen model's config class when the config is loaded, before a run directory exists;
and every packaged config loads, and loads again from the config.yaml a run writes."""

from __future__ import annotations

import dataclasses

import pytest
import yaml

from learner.config import (
    Phase,
    TrainConfig,
    check_precision,
    check_weight_average,
    load_config,
    packaged_configs,
)
from vlndist import cli


def _error(overrides: list[str], config: str = "smoke") -> str:
    with pytest.raises(ValueError) as e:
        load_config(config, overrides)
    return str(e.value)


# --- unknown keys ------------------------------------------------------------------------------------------
def test_an_unknown_key_is_named_with_the_closest_known_one_and_no_list_of_all_keys():
    message = _error(["lerning_rate=0.1"])
    assert message.endswith("smoke.yaml: unknown key 'lerning_rate' (did you mean 'lr'?)"), message
    assert "batch_episodes" not in message and "\n" not in message  # not a dump of the 50-odd keys
    assert "(did you mean 'weight_average'?)" in _error(["weight_avg=0.9"])
    assert "unknown key 'nonsense'" in _error(["nonsense=1"])  # nothing close: no guess


@pytest.mark.parametrize("override, message", [
    ("env.max_step=10", "unknown key 'env.max_step' (did you mean 'env.max_steps'?)"),
    ("synthetic.trian_houses=3", "unknown key 'synthetic.trian_houses' (did you mean 'synthetic.train_houses'?)"),
    ("phases=[{algo: bc, updates: 2}, {algo: dagger, updates: 2, updtes: 3}]",
     "unknown key 'phases.1.updtes' (did you mean 'phases.1.updates'?)"),
    ("model_config.hiden=8", "unknown key 'model_config.hiden' (did you mean 'model_config.hidden'?)"),
    ("features={kind: tsv, file: x.tsv}", "unknown key 'features.file' (known: kind, path)"),  # a small section
])
def test_an_unknown_nested_key_is_named_by_its_dotted_key_with_the_closest_one(override, message):
    assert message in _error([override])


# --- bad values --------------------------------------------------------------------------------------------
def test_every_bad_value_is_named_by_its_dotted_key_in_one_message():
    message = _error(["phases=[{algo: bc, updates: 3}, {algo: dagger, updates: -3}]", "env.max_steps=x",
                      "model_config.hidden=abc", "lr=-1", "envs=true", "lerning_rate=0.1"])
    lines = message.splitlines()
    assert lines[0].endswith("smoke.yaml: 6 problems:"), message
    assert set(lines[1:]) == {
        "  phases.1.updates=-3 is invalid: expected an int >= 0",
        "  env.max_steps='x' is invalid: expected an int",
        "  model_config.hidden='abc' is invalid: expected an int",
        "  lr=-1 is invalid: expected a positive number",
        "  envs=True is invalid: expected an int >= 1",  # a bool is not an int
        "  unknown key 'lerning_rate' (did you mean 'lr'?)",
    }, message


def test_a_bad_nested_phase_value_is_named_by_its_index():
    assert "phases.1.beta0=1.5 is invalid: expected a number in [0, 1]" in _error(
        ["phases=[{algo: bc, updates: 3}, {algo: dagger, updates: 2, beta0: 1.5}]"])
    assert "phases.0.algo='ppo' is invalid: expected one of bc, dagger, reinforce, sac" in _error(
        ["phases=[{algo: ppo, updates: 3}]"])
    assert "phases.0.updates is missing" in _error(["phases=[{algo: bc}]"])
    # an option the phase's algorithm does not read
    assert ("phases.0.il_weight=0.1 is invalid: expected 0.0 for algo='bc' (only reinforce, sac read it)"
            in _error(["phases=[{algo: bc, updates: 2, il_weight: 0.1}]"]))


def test_phases_given_as_a_string_is_a_message_naming_phases_not_a_traceback():
    message = _error(["phases=bc"])
    assert message.endswith("phases='bc' is invalid: expected a list of phases, each a mapping with algo and "
                            "updates"), message
    assert "phases.0='bc' is invalid: expected a phase" in _error(["phases=[bc]"])
    assert "env=3 is invalid: expected a mapping" in _error(["env=3"])


@pytest.mark.parametrize("config, override, message", [
    ("smoke", "env.reward=dist", "env.reward: env option reward='dist' is invalid"),
    ("smoke", "synthetic.train_houses=0", "synthetic.train_houses: SynthConfig.train_houses = 0: must be at least 1"),
    ("smoke", "model_config.heads=3",
     "model_config.hidden: TreeTransformerConfig.hidden (32) must be divisible by heads (3)"),
    ("synthetic_ast_bc", "model_config.tracker=x", "model_config.tracker: tracker must be one of"),  # avast's options
])
def test_a_value_a_section_class_rejects_is_named_by_its_key(config, override, message):
    assert message in _error([override], config)


def test_a_bad_model_config_key_fails_at_load_before_a_run_directory_exists(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("VLNDIST_RUNS", str(tmp_path / "runs"))
    run = tmp_path / "run"
    assert cli.main(["train", "--config", "smoke", "--set", "model_config.nonsense=1", "--out", str(run)]) == 2
    err = capsys.readouterr().err
    assert "vlndist: error: " in err and "unknown key 'model_config.nonsense'" in err, err
    assert "TreeTransformerConfig" in err and "Traceback" not in err
    assert cli.main(["train", "--config", "smoke", "--set", "model_config.depth_embedding=2"]) == 2
    assert "model_config.depth_embedding=2 is invalid: expected true or false" in capsys.readouterr().err
    assert not run.exists() and not (tmp_path / "runs").exists()
    # a key of the other model is not one of this model's
    assert "unknown key 'model_config.tracker'" in _error(["model_config.tracker=ast"])


def test_the_checks_shared_with_the_learner_keep_their_wording():
    with pytest.raises(ValueError, match=r"^precision='fp16' is invalid: expected fp32 or bf16$"):
        check_precision("fp16")
    with pytest.raises(ValueError, match=r"^weight_average=1\.0 is invalid: expected a decay in \[0, 1\) \(0: off\)$"):
        check_weight_average(1.0)
    assert check_weight_average(0) == 0.0 and isinstance(check_weight_average(0), float)
    assert check_precision("bf16") == "bf16"


# --- valid configs -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", sorted(packaged_configs()))
def test_every_packaged_config_loads_and_loads_again_from_the_config_a_run_writes(name, tmp_path):
    config = load_config(name)
    assert config.name and config.phases and all(isinstance(p, Phase) for p in config.phases)
    assert config.env_config and config.feature_spec and config.sac_config  # the derived options build
    written = tmp_path / "config.yaml"  # what learner/setup.py writes into a run directory
    written.write_text(yaml.safe_dump(config.to_dict(), sort_keys=False))
    assert load_config(written) == config


def test_values_stay_as_written_and_the_dataclass_interface_works(monkeypatch):
    monkeypatch.setenv("VLNDIST_TEST_SPLIT", "val_unseen")
    config = load_config("smoke", ["time_budget_s=60", "name=2024", "select_split=${VLNDIST_TEST_SPLIT}",
                                   "train_split=${VLNDIST_TEST_NOT_SET:-train}"])
    assert config.time_budget_s == 60 and isinstance(config.time_budget_s, int)  # an int stays an int
    assert config.name == "2024" and config.select_split == "val_unseen" and config.train_split == "train"
    assert config.env == {"action_space": "tree", "tree_k": 5, "reward": "tree_ndtw", "max_steps": 15}
    assert config.to_dict()["phases"][0] == dataclasses.asdict(config.phases[0])
    other = dataclasses.replace(config, data="/elsewhere")
    assert other.data == "/elsewhere" and other.phases == config.phases
    with pytest.raises(ValueError, match="envs"):
        dataclasses.replace(config, envs=0)  # replace validates again
    config.eval_limit = 4  # attributes stay assignable
    assert config.eval_limit == 4
    defaults = {f.name for f in dataclasses.fields(TrainConfig)}
    assert {"lr", "phases", "model_config", "max_worker_failures"} <= defaults
    assert TrainConfig().phases == [Phase(algo="bc", updates=200)]  # the default phases are Phase too
    with pytest.raises(ValueError, match="phases"):  # built directly, the schema applies too
        TrainConfig(model="avast", phases="sac")
