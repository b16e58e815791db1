"""slamperf.config: YAML + JSON Schema validation, defaults, hashing and flattening."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from slamperf import config
from slamperf.errors import ConfigError

COMMON = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "$id": "common.schema.json",
    "$defs": {"rate": {"type": "number", "minimum": 0}},
}
TRAIN = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "$id": "train.schema.json",
    "type": "object",
    "additionalProperties": False,
    "required": ["epochs"],
    "properties": {
        "epochs": {"type": "integer", "minimum": 1},
        "name": {"type": "string", "default": "run"},
        "optimizer": {
            "type": "object",
            "additionalProperties": False,
            "properties": {
                "lr": {"$ref": "common.schema.json#/$defs/rate", "default": 0.01},
                "momentum": {"type": "number", "default": 0.9},
            },
        },
        "sched": {"$ref": "#/$defs/sched"},
        "needs": {
            "type": "object",
            "required": ["x"],
            "properties": {"x": {"type": "integer"}, "y": {"default": 1}},
        },
        "layers": {
            "type": "array",
            "items": {
                "type": "object",
                "additionalProperties": False,
                "properties": {
                    "width": {"type": "integer", "minimum": 1},
                    "act": {"default": "relu"},
                },
            },
        },
        "choice": {"anyOf": [{"type": "integer"}, {"enum": ["auto"]}]},
    },
    "$defs": {
        "sched": {
            "type": "object",
            "additionalProperties": False,
            "properties": {"gamma": {"type": "number", "default": 0.1}},
        }
    },
}
STUDY = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "$id": "study.schema.json",
    "type": "object",
    "additionalProperties": False,
    "required": ["name"],
    "properties": {"name": {"type": "string"}, "seed": {"type": "integer", "default": 0}},
}


@pytest.fixture
def schema_dir(tmp_path: Path) -> Path:
    folder = tmp_path / "schemas"
    folder.mkdir()
    for schema in (COMMON, TRAIN, STUDY):
        (folder / schema["$id"]).write_text(json.dumps(schema))
    return folder


def write_yaml(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_valid_config_gets_defaults_through_refs(tmp_path: Path, schema_dir: Path) -> None:
    path = write_yaml(tmp_path / "c.yaml", "epochs: 3\noptimizer: {momentum: 0.5}\n")
    got = config.load_config(path, "train", schema_dir=schema_dir)
    assert got == {
        "epochs": 3,
        "name": "run",
        "optimizer": {"lr": 0.01, "momentum": 0.5},
        "sched": {"gamma": 0.1},  # created from a $ref'd object schema
        # "needs" stays absent: its required key x has no default
    }


def test_defaults_fill_array_items(schema_dir: Path) -> None:
    got = config.load_config(
        {"epochs": 1, "layers": [{"width": 2}, {"act": "tanh"}]}, "train", schema_dir=schema_dir
    )
    assert got["layers"] == [{"width": 2, "act": "relu"}, {"act": "tanh"}]


def test_defaults_can_be_switched_off(tmp_path: Path, schema_dir: Path) -> None:
    path = write_yaml(tmp_path / "c.yaml", "epochs: 3\n")
    assert config.load_config(path, "train", schema_dir=schema_dir, defaults=False) == {"epochs": 3}


def test_input_mapping_is_not_mutated(schema_dir: Path) -> None:
    source = {"epochs": 2, "optimizer": {}}
    got = config.load_config(source, "train", schema_dir=schema_dir)
    assert source == {"epochs": 2, "optimizer": {}}
    assert got["optimizer"] == {"lr": 0.01, "momentum": 0.9}


def test_error_names_file_and_key_path(tmp_path: Path, schema_dir: Path) -> None:
    path = write_yaml(tmp_path / "demo.yaml", "epochs: 3\noptimizer:\n  lr: -1\n")
    with pytest.raises(ConfigError) as err:
        config.load_config(path, "train", schema_dir=schema_dir)
    assert str(err.value) == f"{path}: optimizer.lr: -1 is less than the minimum of 0"


def test_all_errors_are_reported(tmp_path: Path, schema_dir: Path) -> None:
    text = "epochs: 0\noptimizer: {lr: x, momentun: 1}\nlayers: [{width: 2}, {width: 0}]\n"
    path = write_yaml(tmp_path / "c.yaml", text)
    with pytest.raises(ConfigError) as err:
        config.load_config(path, "train", schema_dir=schema_dir)
    lines = str(err.value).splitlines()
    assert lines[0].endswith("(4 errors)")
    assert all(line.startswith(f"{path}: ") for line in lines)
    body = "\n".join(lines)
    assert "epochs: 0 is less than the minimum of 1" in body
    assert "optimizer.lr: 'x' is not of type 'number'" in body
    assert (
        "optimizer.momentun: unknown key; did you mean 'momentum'? allowed here: lr, momentum"
        in body
    )
    assert "layers[1].width: 0 is less than the minimum of 1" in body


def test_unknown_top_level_key_and_missing_required(tmp_path: Path, schema_dir: Path) -> None:
    path = write_yaml(tmp_path / "c.yaml", "epochz: 3\n")
    with pytest.raises(ConfigError) as err:
        config.load_config(path, "train", schema_dir=schema_dir)
    text = str(err.value)
    assert "epochs: required key is missing" in text
    assert "epochz: unknown key; did you mean 'epochs'?" in text


def test_any_of_names_every_branch(schema_dir: Path) -> None:
    with pytest.raises(ConfigError) as err:
        config.load_config({"epochs": 1, "choice": "manual"}, "train", schema_dir=schema_dir)
    assert str(err.value) == (
        "<mapping>: choice: 'manual' is not of type 'integer'; or 'manual' is not one of ['auto']"
    )


def test_yaml_problems(tmp_path: Path, schema_dir: Path) -> None:
    cases = {
        "dup.yaml": (
            "epochs: 1\nepochs: 2\n",
            r"dup.yaml:2:1: invalid YAML: duplicate key 'epochs'",
        ),
        "bad.yaml": ("epochs: [1\n", r"bad.yaml:2:1: invalid YAML"),
        "empty.yaml": ("", r"empty.yaml: expected a mapping .* got an empty file"),
        "list.yaml": ("- 1\n", r"list.yaml: expected a mapping .* got list"),
    }
    for name, (text, pattern) in cases.items():
        path = write_yaml(tmp_path / name, text)
        with pytest.raises(ConfigError, match=pattern):
            config.load_config(path, "train", schema_dir=schema_dir)
    with pytest.raises(ConfigError, match=r"missing.yaml: cannot read"):
        config.load_config(tmp_path / "missing.yaml", "train", schema_dir=schema_dir)


def test_exponent_without_dot_is_a_float(tmp_path: Path, schema_dir: Path) -> None:
    path = write_yaml(tmp_path / "c.yaml", "epochs: 1\noptimizer: {lr: 1e-3, momentum: -2E+1}\n")
    got = config.load_config(path, "train", schema_dir=schema_dir)
    assert got["optimizer"] == {"lr": 0.001, "momentum": -20.0}
    assert config.read_yaml(write_yaml(tmp_path / "s.yaml", "a: e5\nb: '1e3'\n")) == {
        "a": "e5",
        "b": "1e3",
    }


def test_schema_problems(tmp_path: Path, schema_dir: Path) -> None:
    with pytest.raises(
        ConfigError, match=r"no schema nope.schema.json in .* \(have: common, study, train\)"
    ):
        config.load_config({}, "nope", schema_dir=schema_dir)
    (schema_dir / "broken.schema.json").write_text("{not json")
    with pytest.raises(ConfigError, match=r"broken.schema.json: not a readable JSON schema"):
        config.load_config({"epochs": 1}, "train", schema_dir=schema_dir)
    (schema_dir / "broken.schema.json").write_text('{"$id": "other.json"}')
    with pytest.raises(ConfigError, match=r"broken.schema.json: \$id is 'other.json'"):
        config.load_config({"epochs": 1}, "train", schema_dir=schema_dir)
    (schema_dir / "broken.schema.json").write_text('{"type": 5}')
    with pytest.raises(ConfigError, match=r"broken.schema.json: invalid schema"):
        config.load_config({"epochs": 1}, "train", schema_dir=schema_dir)
    (schema_dir / "broken.schema.json").write_text('{"$ref": "absent.schema.json"}')
    with pytest.raises(ConfigError, match=r"unresolvable \$ref"):
        config.load_config({}, "broken", schema_dir=schema_dir)


def test_bad_default_in_schema_is_caught(tmp_path: Path) -> None:
    schema = {"type": "object", "properties": {"n": {"type": "integer", "default": "ten"}}}
    (tmp_path / "s.schema.json").write_text(json.dumps(schema))
    with pytest.raises(ConfigError, match=r"n: 'ten' is not of type 'integer' \(after filling in"):
        config.load_config({}, "s", schema_dir=tmp_path)


def test_load_study_validates_each_section(tmp_path: Path, schema_dir: Path) -> None:
    path = write_yaml(tmp_path / "study.yaml", "study: {name: demo}\ntrain:\n  epochs: 2\n")
    got = config.load_study(path, required=["study"], schema_dir=schema_dir)
    assert got["study"] == {"name": "demo", "seed": 0}
    assert got["train"]["optimizer"]["lr"] == 0.01

    bad = "study: {seed: 1}\ntrian: {}\ntrain:\n  epochs: 2\n  optimizer: {lr: -1}\n"
    path = write_yaml(tmp_path / "bad.yaml", bad)
    with pytest.raises(ConfigError) as err:
        config.load_study(path, schema_dir=schema_dir)
    text = str(err.value)
    assert f"{path}: train.optimizer.lr: -1 is less than the minimum of 0" in text
    assert "study.name: required key is missing" in text
    assert "trian: unknown section; did you mean 'train'? known: study, train" in text
    with pytest.raises(ConfigError, match=r"<mapping>: study: required section is missing"):
        config.load_study({"train": {"epochs": 1}}, required=["study"], schema_dir=schema_dir)


def test_real_schema_folder_is_consistent() -> None:
    names = config.available_schemas()
    assert {"common", "study"} <= set(names)
    got = config.load_config({"name": "demo"}, "study")
    assert got == {"name": "demo", "seed": 0}
    with pytest.raises(ConfigError, match=r"name: 'two words' does not match"):
        config.load_config({"name": "two words"}, "study")
    # every section schema (other engineers' too) loads, resolves its $refs and is valid
    for name in names:
        registry, contents = config._schema(name, config.SCHEMA_DIR)
        config._errors({}, contents, registry)


def test_real_train_schema_rejects_unknown_key() -> None:
    if "train" not in config.available_schemas():
        pytest.skip("train.schema.json not written yet")
    with pytest.raises(ConfigError, match=r"train.bogus: unknown key; allowed here: .*epochs"):
        config.load_study({"train": {"bogus": 1}})


def test_config_hash_is_stable_and_order_free() -> None:
    a = {"train": {"lr": 0.1, "epochs": 3}, "study": {"name": "x"}}
    b = {"study": {"name": "x"}, "train": {"epochs": 3, "lr": 0.1}}
    assert config.config_hash(a) == config.config_hash(b)
    assert len(config.config_hash(a)) == 16
    # the hash of this canonical text is fixed for all time: run ids must not drift
    assert config.canonical_json(a) == '{"study":{"name":"x"},"train":{"epochs":3,"lr":0.1}}'
    assert config.config_hash({"a": 1}) == "015abd7f5cc57a2d"
    assert config.config_hash({"a": 1}) != config.config_hash({"a": 1.0})
    assert config.config_hash({"p": Path("x/y")}) == config.config_hash({"p": "x/y"})
    with pytest.raises(ConfigError, match="not JSON"):
        config.config_hash({"a": object()})
    with pytest.raises(ConfigError, match="cannot be hashed"):
        config.config_hash({"a": float("nan")})


def test_config_hash_is_sha256_of_the_sorted_compact_json() -> None:
    # the text written out by hand: the hash of every existing run id and MLflow tag
    value = {"train": {"lrs": {"new": 1e-3}, "epochs": 3}, "grid": [1, "a", None, True]}
    text = b'{"grid":[1,"a",null,true],"train":{"epochs":3,"lrs":{"new":0.001}}}'
    assert config.config_hash(value) == hashlib.sha256(text).hexdigest()[:16]


def test_flatten() -> None:
    nested = {"train": {"optimizer": {"lr": 0.1}, "layers": [1, 2], "empty": {}}, "seed": 0}
    assert config.flatten(nested) == {
        "train.optimizer.lr": 0.1,
        "train.layers": [1, 2],
        "train.empty": {},
        "seed": 0,
    }
    with pytest.raises(ConfigError, match=r"train.'a.b': keys must be strings without '.'"):
        config.flatten({"train": {"a.b": 1}})


def test_each_missing_required_key_is_named_once(tmp_path: Path) -> None:
    schema = {
        "type": "object",
        "required": ["a", "b"],
        "properties": {"c": {"type": "object", "required": ["x"]}},
    }
    (tmp_path / "s.schema.json").write_text(json.dumps(schema))
    with pytest.raises(ConfigError) as err:
        config.load_config({"c": {}}, "s", schema_dir=tmp_path)
    assert str(err.value).splitlines() == [
        "<mapping>: a: required key is missing (3 errors)",
        "<mapping>: b: required key is missing",
        "<mapping>: c.x: required key is missing",
    ]


def test_an_edited_schema_is_never_served_from_the_cache(schema_dir: Path) -> None:
    """The checked schemas are reused between loads, but an edit to any file is seen."""
    assert config.load_config({"name": "a"}, "study", schema_dir=schema_dir)["seed"] == 0
    edited = {**STUDY, "properties": {**STUDY["properties"], "seed": {"type": "integer",
              "default": 7}}}  # fmt: skip
    (schema_dir / "study.schema.json").write_text(json.dumps(edited, indent=1))
    assert config.load_config({"name": "a"}, "study", schema_dir=schema_dir)["seed"] == 7
    (schema_dir / "study.schema.json").write_text("{not json")
    with pytest.raises(ConfigError, match="study.schema.json: not a readable JSON"):
        config.load_config({"name": "a"}, "study", schema_dir=schema_dir)


def _demo_layers(tmp_path: Path, override: dict) -> list[config.Layer]:
    demo = Path(__file__).resolve().parents[1] / "configs" / "demo.yaml"
    layer = tmp_path / "overrides.yaml"
    layer.write_text(json.dumps(override))  # JSON is YAML
    return config.read_layers([demo, layer], {})


def test_layers_merge_as_snakemake_merges_them(tmp_path: Path) -> None:
    """Later layers win key by key; sections the override does not name stay whole."""
    from snakemake.utils import update_config

    override = {"train": {"epochs": 3, "model": {"input_size": [32, 96]}}}
    layers = _demo_layers(tmp_path, override)
    want = config.read_yaml(layers[0].source)
    update_config(want, override)  # Snakemake's own merge, the reference
    assert config.merged(layers[0].data, layers[1].data) == want
    resolved = config.resolve_study(layers)
    demo_batch = config.read_yaml(layers[0].source)["train"]["batch_size"]
    assert resolved["train"]["epochs"] == 3 and resolved["train"]["batch_size"] == demo_batch
    assert resolved["train"]["model"]["input_size"] == [32, 96]
    assert resolved["train"]["model"]["arch"] == "alexnet"  # from demo.yaml, under the override
    assert resolved["slam"]["backends"] == ["orbslam3", "kiss-icp"]
    kitti = config.Layer("--config", {"kitti_root": "/k"})  # what --config kitti_root=/k gives
    resolved = config.resolve_study(
        [config.Layer("s.yaml", {"data": {"sequences": ["00"]}}), kitti]
    )
    assert resolved == {"data": {"sequences": ["00"], "kitti_root": "/k"}}


def test_a_bad_value_is_blamed_on_the_layer_that_gave_it(tmp_path: Path) -> None:
    layers = _demo_layers(tmp_path, {"train": {"epochs": 0}})
    with pytest.raises(ConfigError) as err:
        config.resolve_study(layers)
    assert str(err.value) == f"{layers[1].source}: train.epochs: 0 is less than the minimum of 1"
    layers = [*layers[:1], config.Layer(config.COMMAND_LINE, {"study": {"seed": "x"}})]
    with pytest.raises(ConfigError, match=r"^--config: study.seed: 'x' is not of type 'integer'$"):
        config.resolve_study(layers)
    # a key missing everywhere is named after the last layer that holds most of its path
    layers = [config.Layer("a.yaml", {"study": {"seed": 1}}), config.Layer("b.yaml", {"data": {}})]
    with pytest.raises(ConfigError, match=r"^a.yaml: study.name: required key is missing"):
        config.resolve_study(layers)
    # an unknown key in two layers: the later one is named, with both errors counted
    layers = _demo_layers(tmp_path, {"slam": {"backend": ["x"]}, "train": {"epoch": 1}})
    message = str(pytest.raises(ConfigError, config.resolve_study, layers).value)
    assert message.count("overrides.yaml: ") == 2 and "(2 errors)" in message
    assert "demo.yaml" not in message


def test_resolved_file_rewritten_only_on_change_and_dated_by_its_sources(tmp_path: Path) -> None:
    layers = _demo_layers(tmp_path, {"train": {"epochs": 2}})
    resolved = config.resolve_study(layers)
    out = tmp_path / "results" / "config.yaml"
    source_mtime = max(Path(layer.source).stat().st_mtime for layer in layers)
    config.write_resolved(resolved, out, layers)
    assert out.stat().st_mtime == source_mtime  # as old as its newest source file
    assert config.load_study(out) == resolved  # the stages read back the same config
    inode = out.stat().st_ino
    config.write_resolved(resolved, out, layers)
    assert out.stat().st_ino == inode  # same text: not written again
    changed = config.resolve_study([*layers, config.Layer("--config", {"study": {"seed": 4}})])
    config.write_resolved(changed, out, layers)
    assert out.stat().st_ino != inode and config.read_yaml(out)["study"]["seed"] == 4


def test_command_line_values_read_as_yaml_files_are() -> None:
    assert config.parse_value("1e-3") == 0.001  # YAML 1.2, as in files; PyYAML says '1e-3'
    assert config.parse_value("[1, 2]") == [1, 2] and config.parse_value("'00'") == "00"
    with pytest.raises(ConfigError, match=r"'\[1': not a YAML value"):
        config.parse_value("[1")


def test_plain_copy_is_a_deep_copy_that_shares_nothing_mutable() -> None:
    import copy

    value = {"a": [1, {"b": [2.5, "x"]}], "t": ({"c": 1}, 2), "n": None}
    copied = config.plain_copy(value)
    assert copied == copy.deepcopy(value) and type(copied["t"]) is tuple
    copied["a"][1]["b"].append(3)
    copied["t"][0]["c"] = 9
    assert value == {"a": [1, {"b": [2.5, "x"]}], "t": ({"c": 1}, 2), "n": None}


def test_dump_yaml_writes_what_safe_dump_writes_and_reads_back(tmp_path: Path) -> None:
    import yaml

    data = {"z": {"lr": 1e-3, "name": "ünï", "list": [1, 2.0, "3"], "on": True}, "a": None}
    text = config.dump_yaml(data)
    assert text == yaml.safe_dump(data, sort_keys=False)
    assert config.dump_yaml(data, sort_keys=True) == yaml.safe_dump(data, sort_keys=True)
    (tmp_path / "c.yaml").write_text(text)
    assert config.read_yaml(tmp_path / "c.yaml") == data
