"""YAML configuration validated against the JSON Schemas in ``slamperf/schemas/``.

A config is validated once, at the edge, against ``<schema>.schema.json`` (Draft 2020-12);
``$ref`` between the files of the schema folder is resolved through a ``referencing``
registry (a file's ``$id``, when present, must equal its file name). Every error is reported,
each as ``FILE: key.path: what was wrong``; unknown keys (``additionalProperties: false``)
are named with the keys allowed there. After validation, schema ``default`` values are filled
in (see :func:`apply_defaults`) and the result is validated again, so a bad default in a
schema is caught too. Stages turn their section of the returned plain dict into typed objects.
"""

from __future__ import annotations

import copy
import difflib
import functools
import hashlib
import json
import os
import re
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jsonschema
import yaml
from referencing import Registry, Resource
from referencing.exceptions import Unresolvable
from referencing.jsonschema import DRAFT202012

from slamperf.atomic import write_text
from slamperf.errors import ConfigError

SCHEMA_DIR = Path(__file__).with_name("schemas")
SCHEMA_SUFFIX = ".schema.json"
#: Schema files that hold shared definitions, not a section of a study config.
SHARED_SCHEMAS = frozenset({"common"})
_MAX_MESSAGE = 240
#: Keys that are not keys, with what to write instead: each value has one name.
RENAMED: dict[tuple[str, ...], str] = {
    ("train", "K"): "the class count is labels.classes (the labels are cut into that many "
    "classes and the model gets one output per class); set it there",
}


# ---------------------------------------------------------------------------------- YAML
class _Loader(yaml.SafeLoader):
    """SafeLoader that rejects duplicate keys and reads ``1e-3`` as a float (YAML 1.2).

    PyYAML follows YAML 1.1, where ``1e-3`` (no dot) is a *string*; a learning rate written
    that way would fail a ``number`` schema with a confusing message.
    """

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: set[Any] = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            if key in seen:
                mark = key_node.start_mark
                raise yaml.constructor.ConstructorError(None, None, f"duplicate key {key!r}", mark)
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:\d[\d_]*)?(?:\.\d*)?[eE][-+]?\d+$"),
    list("-+0123456789."),
)


#: libyaml's emitter where PyYAML was built with it: the same text as ``yaml.SafeDumper``
#: (the values are still represented by PyYAML's Python SafeRepresenter; only the layout is
#: C), ~5x faster, which a grid pays once per point (1,000 resolved configs of the KITTI
#: study: 3.4 s with the Python emitter, 0.6 s with libyaml, on a quiet machine).
_DUMPER: type = getattr(yaml, "CSafeDumper", yaml.SafeDumper)


def dump_yaml(data: Mapping[str, Any], sort_keys: bool = False) -> str:
    """``data`` (plain YAML values) as block-style YAML text, as ``yaml.safe_dump`` writes it."""
    return yaml.dump(dict(data), Dumper=_DUMPER, sort_keys=sort_keys)


def plain_copy(value: Any) -> Any:
    """A deep copy of a config value made of dicts, lists and tuples of immutable scalars.

    What ``copy.deepcopy`` gives for such data, without its memo bookkeeping: a grid copies
    its base config per point, and ``deepcopy`` was half of expanding a 1,000-point grid of
    the KITTI study. Anything else (a date, a path) is immutable and shared.
    """
    if isinstance(value, dict):
        return {key: plain_copy(item) for key, item in value.items()}
    if isinstance(value, list):
        return [plain_copy(item) for item in value]
    if isinstance(value, tuple):
        return tuple(plain_copy(item) for item in value)
    return value


def read_yaml(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Parse a YAML file whose top level is a mapping (errors name file, line and column)."""
    path = Path(path)
    try:
        data = yaml.load(path.read_text(), Loader=_Loader)
    except OSError as err:
        raise ConfigError(f"{path}: cannot read: {err}") from err
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f":{mark.line + 1}:{mark.column + 1}" if mark else ""
        problem = getattr(err, "problem", None) or str(err)
        raise ConfigError(f"{path}{where}: invalid YAML: {problem}") from err
    if not isinstance(data, dict):
        kind = "an empty file" if data is None else type(data).__name__
        raise ConfigError(f"{path}: expected a mapping of keys at the top level, got {kind}")
    return data


# ------------------------------------------------------------------------------- schemas
def _registry(schema_dir: Path) -> Registry:
    """Every ``*.schema.json`` of ``schema_dir``, keyed by file name, each checked.

    Checking every schema costs about a second of CPU, paid at each Snakemake parse and each
    stage start; the result is reused while no schema file's name, size or mtime changes, so
    an edited schema is still never served stale.
    """
    files = sorted(schema_dir.glob(f"*{SCHEMA_SUFFIX}"))
    stamp = tuple((f.name, f.stat().st_size, f.stat().st_mtime_ns) for f in files)
    return _checked_registry(schema_dir, stamp)


@functools.lru_cache(maxsize=8)
def _checked_registry(schema_dir: Path, stamp: tuple[tuple[str, int, int], ...]) -> Registry:
    resources = []
    for name, _, _ in stamp:
        file = schema_dir / name
        try:
            contents = json.loads(file.read_text())
        except (OSError, ValueError) as err:
            raise ConfigError(f"{file}: not a readable JSON schema: {err}") from err
        if not isinstance(contents, dict):
            raise ConfigError(f"{file}: a schema must be a JSON object")
        if contents.get("$id", file.name) != file.name:
            raise ConfigError(f"{file}: $id is {contents['$id']!r}, expected {file.name!r}")
        try:
            jsonschema.Draft202012Validator.check_schema(contents)
        except jsonschema.SchemaError as err:
            raise ConfigError(f"{file}: invalid schema: {err.message}") from err
        resources.append((file.name, Resource.from_contents(contents, DRAFT202012)))
    return Registry().with_resources(resources)


def available_schemas(schema_dir: str | os.PathLike[str] = SCHEMA_DIR) -> list[str]:
    """Names ``X`` of the ``X.schema.json`` files in ``schema_dir``, sorted."""
    return sorted(
        p.name.removesuffix(SCHEMA_SUFFIX) for p in Path(schema_dir).glob(f"*{SCHEMA_SUFFIX}")
    )


def _schema(name: str, schema_dir: Path) -> tuple[Registry, dict[str, Any]]:
    registry = _registry(schema_dir)
    uri = f"{name}{SCHEMA_SUFFIX}"
    try:
        return registry, registry.contents(uri)
    except LookupError:
        known = ", ".join(available_schemas(schema_dir)) or "none"
        raise ConfigError(f"no schema {uri} in {schema_dir} (have: {known})") from None


# ---------------------------------------------------------------------------- validation
def _key_path(parts: Iterable[Any]) -> str:
    out = ""
    for part in parts:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "(top level)"


#: A problem found in a config: the key path it is at, and what is wrong there.
Problem = tuple[tuple[Any, ...], str]


def _describe(error: jsonschema.ValidationError, prefix: tuple[Any, ...]) -> list[Problem]:
    """One or more (key path, message) problems for a validation error."""
    path = prefix + tuple(error.absolute_path)
    if error.validator == "additionalProperties" and isinstance(error.instance, dict):
        # the object schema holding additionalProperties (jsonschema also types it as a bool
        # schema, ``true``/``false``, which has no keywords)
        schema = error.schema if isinstance(error.schema, Mapping) else {}
        allowed = sorted(schema.get("properties", {}))
        patterns = list(schema.get("patternProperties", {}))
        problems: list[Problem] = []
        for key in error.instance:
            if key in allowed or any(re.search(p, str(key)) for p in patterns):
                continue
            at = (*path, key)
            if at in RENAMED:
                problems.append((at, f"not a key; {RENAMED[at]}"))
                continue
            hint = difflib.get_close_matches(str(key), allowed, n=1)
            hint_text = f"did you mean {hint[0]!r}? " if hint else ""
            problems.append(
                (at, f"unknown key; {hint_text}allowed here: {', '.join(allowed) or 'none'}")
            )
        return problems
    required = error.validator_value  # the schema's list of required keys
    if (
        error.validator == "required"
        and isinstance(error.instance, dict)
        and isinstance(required, list)
    ):
        missing = [k for k in required if k not in error.instance]
        return [((*path, key), "required key is missing") for key in missing]
    if error.context:  # anyOf/oneOf: name every branch, or the nested one that came closest
        branches = _branches(error.context)
        fits = _fitting_branch(branches)
        if fits:  # one branch has the value's type (a mapping's, say): only its errors count
            return [p for e in fits for p in _describe(e, prefix)]
        if all(not e.relative_path for e in error.context):
            messages = dict.fromkeys(e.message for errs in branches for e in errs)
            return [(path, _short("; or ".join(messages)))]
        best = jsonschema.exceptions.best_match(error.context)
        return [(path + tuple(best.relative_path), _short(best.message))]
    return [(path, _short(error.message))]


def _branches(
    context: Iterable[jsonschema.ValidationError],
) -> list[list[jsonschema.ValidationError]]:
    """An anyOf/oneOf's errors per branch, without a ``type`` error where the same place has
    an ``enum`` one: the enum names the values expected there, which says their type too."""
    branches: dict[Any, list[jsonschema.ValidationError]] = {}
    for err in context:
        branches.setdefault(err.relative_schema_path[0], []).append(err)
    out = []
    for errs in branches.values():
        listed = {tuple(e.relative_path) for e in errs if e.validator == "enum"}
        out.append(
            [e for e in errs if e.validator != "type" or tuple(e.relative_path) not in listed]
        )
    return out


def _fitting_branch(
    branches: list[list[jsonschema.ValidationError]],
) -> list[jsonschema.ValidationError]:
    """The errors of the one branch whose type the value has, when they lie inside the value,
    else ``[]``.

    ``slam.runtime: {orbslam2: podmn}`` fails the string branch by its type and the mapping
    branch at ``slam.runtime.orbslam2``; only the second says what is wrong.
    """
    # a branch for another type fails at the value itself: by its type, or by an enum (of
    # scalars, which a mapping or list never is: only those can have errors inside)
    fitting = [
        errs
        for errs in branches
        if not any(e.validator in ("type", "enum") and not e.relative_path for e in errs)
    ]
    if len(fitting) != 1 or len(branches) == 1 or all(not e.relative_path for e in fitting[0]):
        return []  # a scalar wrong in every branch: name them all ("an integer; or 'auto'")
    return fitting[0]


def _short(message: str) -> str:
    return message if len(message) <= _MAX_MESSAGE else message[: _MAX_MESSAGE - 1] + "…"


def _errors(
    instance: Any, schema: Mapping[str, Any], registry: Registry, prefix: tuple[Any, ...] = ()
) -> list[Problem]:
    validator = jsonschema.Draft202012Validator(schema, registry=registry)
    try:
        found = sorted(validator.iter_errors(instance), key=lambda e: [str(p) for p in e.path])
        # one error per missing required key would repeat the same lines: keep each once
        return list(dict.fromkeys(p for err in found for p in _describe(err, prefix)))
    except Unresolvable as err:
        raise ConfigError(f"{schema.get('$id', 'schema')}: unresolvable $ref {err}") from err


def apply_defaults(instance: Any, schema: Mapping[str, Any], registry: Registry) -> Any:
    """A copy of ``instance`` with schema ``default`` values filled in, recursively.

    A missing property takes its ``default``; a missing property without one whose schema is
    an object (``type: object`` with ``properties``) is created as ``{}`` and filled in turn,
    unless that leaves one of its ``required`` keys missing (then it stays absent). Objects in
    arrays are filled through ``items``. Only ``properties``, ``items`` and ``$ref`` are
    followed: defaults under anyOf/oneOf/if are ambiguous and left alone.
    """
    resolver = registry.resolver(schema.get("$id", ""))

    def resolve(sub: Mapping[str, Any], res: Any) -> tuple[Mapping[str, Any], Any]:
        while "$ref" in sub:
            resolved = res.lookup(sub["$ref"])
            sub, res = resolved.contents, resolved.resolver
        return sub, res

    def fill(value: Any, sub: Mapping[str, Any], res: Any) -> Any:
        sub, res = resolve(sub, res)
        if isinstance(value, list) and isinstance(sub.get("items"), dict):
            return [fill(item, sub["items"], res) for item in value]
        if not isinstance(value, dict) or "properties" not in sub:
            return copy.deepcopy(value)
        out = {key: copy.deepcopy(v) for key, v in value.items()}
        for key, prop in sub["properties"].items():
            prop_schema, prop_res = resolve(prop, res)
            if key in out:
                out[key] = fill(out[key], prop_schema, prop_res)
            elif "default" in prop or "default" in prop_schema:
                out[key] = copy.deepcopy(prop.get("default", prop_schema.get("default")))
            elif prop_schema.get("type") == "object" and "properties" in prop_schema:
                made = fill({}, prop_schema, prop_res)
                if all(req in made for req in prop_schema.get("required", ())):
                    out[key] = made
        return out

    return fill(instance, schema, resolver)


def _source(source: str | os.PathLike[str] | Mapping[str, Any]) -> tuple[str, dict[str, Any]]:
    if isinstance(source, Mapping):
        return "<mapping>", copy.deepcopy(dict(source))
    return str(source), read_yaml(source)


def _validated(
    data: Any,
    schema: str,
    schema_dir: Path,
    defaults: bool,
    prefix: tuple[Any, ...] = (),
    pointer: str = "",
) -> tuple[Any, list[Problem]]:
    """``data`` (with defaults filled in when it is valid) and its problems.

    ``pointer``: validate against the part ``<schema>.schema.json#<pointer>`` of the file
    (``/$defs/spec``: a grid file; ``/properties/kiss-icp``: one backend's options).
    """
    registry, contents = _schema(schema, schema_dir)
    if pointer:
        uri = f"{schema}{SCHEMA_SUFFIX}#{pointer}"
        try:
            registry.resolver().lookup(uri)
        except Unresolvable:
            raise ConfigError(f"no {uri} in {schema_dir}") from None
        contents = {"$ref": uri}
    problems = _errors(data, contents, registry, prefix)
    if problems or not defaults:
        return data, problems
    filled = apply_defaults(data, contents, registry)
    bad_defaults = _errors(filled, contents, registry, prefix)
    return filled, [
        (path, f"{message} (after filling in defaults of {schema})")
        for path, message in bad_defaults
    ]


#: Names a study config's problem after where its value came from (see :func:`resolve_study`).
Origin = Callable[[tuple[Any, ...]], str]


def _raise(origin: str | Origin, problems: list[Problem]) -> None:
    """Raise one ConfigError with every problem, one ``SOURCE: key.path: message`` a line."""
    if not problems:
        return
    name = origin if callable(origin) else (lambda _path: origin)
    lines = [f"{name(path)}: {_key_path(path)}: {message}" for path, message in problems]
    count = f" ({len(lines)} errors)" if len(lines) > 1 else ""
    raise ConfigError(lines[0] + count + "".join(f"\n{line}" for line in lines[1:]))


def load_config(
    source: str | os.PathLike[str] | Mapping[str, Any],
    schema: str,
    *,
    pointer: str = "",
    schema_dir: str | os.PathLike[str] = SCHEMA_DIR,
    defaults: bool = True,
    prefix: tuple[Any, ...] = (),
    name: str | None = None,
) -> dict[str, Any]:
    """Read a YAML file (or take a mapping) and validate it against ``<schema>.schema.json``.

    Returns a new plain dict, with schema defaults filled in unless ``defaults`` is False.
    ``pointer`` picks a part of the schema (``/$defs/spec``); ``prefix`` is the key path of
    ``source`` inside a study config and ``name`` what to call it, for messages.
    Raises :class:`ConfigError` listing every problem, one ``FILE: key.path: message`` a line.
    """
    found, data = _source(source)
    data, problems = _validated(data, schema, Path(schema_dir), defaults, prefix, pointer)
    _raise(name or found, problems)
    return data


def load_study(
    source: str | os.PathLike[str] | Mapping[str, Any],
    *,
    required: Iterable[str] = (),
    schema_dir: str | os.PathLike[str] = SCHEMA_DIR,
    defaults: bool = True,
    origin: Origin | None = None,
) -> dict[str, Any]:
    """Validate a study config: each top-level section ``X`` against ``X.schema.json``.

    A top-level key without a section schema is an unknown key; sections in ``required``
    must be present. Errors of all sections are reported together, each named after
    ``origin(key path)`` when given, else the file (``<mapping>`` for a mapping).
    """
    name, data = _source(source)
    schema_dir = Path(schema_dir)
    sections = [s for s in available_schemas(schema_dir) if s not in SHARED_SCHEMAS]
    problems: list[Problem] = [
        ((s,), "required section is missing") for s in required if s not in data
    ]
    out: dict[str, Any] = {}
    for key, value in data.items():
        if key not in sections:
            hint = difflib.get_close_matches(str(key), sections, n=1)
            hint_text = f"did you mean {hint[0]!r}? " if hint else ""
            problems.append(((key,), f"unknown section; {hint_text}known: {', '.join(sections)}"))
            continue
        out[key], found = _validated(value, key, schema_dir, defaults, (key,))
        problems += found
    _raise(origin or name, problems)
    return out


# ------------------------------------------------------------------- layered study configs
#: How Snakemake's ``--config KEY=VALUE`` values are named in error messages.
COMMAND_LINE = "--config"


@dataclass(frozen=True)
class Layer:
    """One source of a study config: a YAML file, or the command line's ``--config`` values."""

    source: str
    data: Mapping[str, Any]


def read_layers(
    files: Iterable[str | os.PathLike[str]], overrides: Mapping[str, Any]
) -> list[Layer]:
    """The layers of a workflow's config: each ``--configfile`` (read strictly, in order),
    then the ``--config`` values when there are any."""
    layers = [Layer(str(f), read_yaml(f)) for f in files]
    if overrides:
        layers.append(Layer(COMMAND_LINE, copy.deepcopy(dict(overrides))))
    return layers


def merged(base: Mapping[str, Any], update: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` updated by ``update`` as Snakemake merges config layers: mappings key by key
    (recursively), anything else replaced."""
    out = copy.deepcopy(dict(base))
    for key, value in update.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = merged(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _fold_kitti_root(data: Mapping[str, Any]) -> dict[str, Any]:
    """A top-level ``kitti_root`` (what ``--config kitti_root=DIR`` sets) goes to data."""
    out = copy.deepcopy(dict(data))
    root = out.pop("kitti_root", None)
    if root is not None:
        data_section = out.get("data")
        out["data"] = {**(data_section if isinstance(data_section, Mapping) else {})}
        out["data"]["kitti_root"] = str(root)
    return out


def _has(data: Any, path: tuple[Any, ...]) -> int:
    """How many leading keys of ``path`` exist in ``data``."""
    depth = 0
    for part in path:
        if not isinstance(data, Mapping) or part not in data:
            break
        data, depth = data[part], depth + 1
    return depth


def _origin(layers: list[Layer]) -> Origin:
    """The layer a key path's value came from: the last one holding the whole path (or, for
    a missing key, the most of it)."""

    def name(path: tuple[Any, ...]) -> str:
        depth = [_has(layer.data, path) for layer in layers]
        best = max(depth)
        return next(layers[i].source for i in reversed(range(len(layers))) if depth[i] == best)

    return name


def resolve_study(layers: list[Layer], required: Iterable[str] = ()) -> dict[str, Any]:
    """Merge ``layers`` (later ones win, see :func:`merged`) and validate the result.

    Each problem is named after the layer its value came from: ``overrides.yaml:
    train.epochs: ...`` or ``--config: study.seed: ...``.
    """
    layers = [Layer(layer.source, _fold_kitti_root(layer.data)) for layer in layers]
    data: dict[str, Any] = {}
    for layer in layers:
        data = merged(data, layer.data)
    return load_study(data, required=required, origin=_origin(layers) if layers else None)


def study_config(
    raw: Mapping[str, Any], source: str = "config", required: Iterable[str] = ()
) -> dict[str, Any]:
    """Validate one study config mapping (``kitti_root`` at the top goes to data).

    ``source`` names the config in error messages (its file, when it came from one).
    """
    return resolve_study([Layer(source, raw)], required)


def write_resolved(config: Mapping[str, Any], path: Path, sources: list[Layer]) -> Path:
    """Write the resolved study config ``config`` to ``path`` for every stage to read.

    Rewritten only when its text changes, and stamped with the newest mtime of the source
    files: a stage that takes it as input reruns when a config file is edited (as when it
    took the file itself) but not merely because the workflow was parsed again.
    """
    files = [layer.source for layer in sources if layer.source != COMMAND_LINE]
    header = f"# resolved by the workflow from {', '.join(s.source for s in sources)}\n"
    text = header + dump_yaml(config)
    if not path.exists() or path.read_text() != text:
        write_text(path, text)
    stamp = max((Path(f).stat().st_mtime for f in files), default=None)
    if stamp is not None and path.stat().st_mtime != stamp:
        os.utime(path, (stamp, stamp))
    return path


def parse_value(text: str) -> Any:
    """A value given on a command line (``--set KEY=VALUE``), read as YAML as files are."""
    try:
        return yaml.load(text, Loader=_Loader)
    except yaml.YAMLError as err:
        raise ConfigError(f"{text!r}: not a YAML value: {err}") from err


# ----------------------------------------------------------------------- hashing, params
def canonical_json(mapping: Mapping[str, Any]) -> str:
    """Sorted-key compact JSON (paths as strings, tuples as lists); NaN/inf are refused.

    ``1`` and ``1.0`` stay different, as they are different YAML values.
    """

    def plain(value: Any) -> Any:
        if isinstance(value, os.PathLike):
            return os.fspath(value)
        raise ConfigError(f"config value {value!r} of type {type(value).__name__} is not JSON")

    try:
        return json.dumps(
            mapping, sort_keys=True, separators=(",", ":"), allow_nan=False, default=plain
        )
    except (ValueError, TypeError) as err:
        raise ConfigError(f"config cannot be hashed: {err}") from err


#: ``train`` keys a stereo model never reads, added after stereo runs were first hashed:
#: hashed only when ``train.model.input`` is not ``stereo``, so every stereo run (and grid
#: point) keeps its id (tests/test_workflow.py pins the demo study's)
LIDAR_ONLY_KEYS = (("model", "input"), ("model", "range_image"), ("lidar_cache",))


def _hashed(mapping: Mapping[str, Any]) -> Mapping[str, Any]:
    """``mapping`` without the :data:`LIDAR_ONLY_KEYS` of a stereo ``train`` section."""
    train = mapping.get("train")
    if not isinstance(train, Mapping):
        return mapping
    model = train.get("model")
    if not isinstance(model, Mapping) or model.get("input", "stereo") != "stereo":
        return mapping
    section: dict[str, Any] = dict(train)  # a copy: the caller's mapping is left as it is
    section["model"] = dict(model)
    for *parents, key in LIDAR_ONLY_KEYS:
        node = section
        for parent in parents:
            node = node[parent]
        node.pop(key, None)
    return {**mapping, "train": section}


def config_hash(mapping: Mapping[str, Any]) -> str:
    """First 16 hex digits of SHA-256 over :func:`canonical_json`: a stable run id.

    A stereo ``train`` section is hashed without the lidar keys (:data:`LIDAR_ONLY_KEYS`).
    """
    return hashlib.sha256(canonical_json(_hashed(mapping)).encode()).hexdigest()[:16]


def flatten(mapping: Mapping[str, Any], prefix: str = "", *, strict: bool = True) -> dict[str, Any]:
    """``{"a": {"b": 1}, "c": [1, 2]}`` → ``{"a.b": 1, "c": [1, 2]}`` (values kept as they are).

    An empty mapping stays as ``{}`` so no key is lost; a key containing ``.`` would make the
    result ambiguous and is refused, unless ``strict`` is False (for searching a document
    such as a label sidecar, whose keys include file names, by key path).
    """
    out: dict[str, Any] = {}
    for key, value in mapping.items():
        if strict and (not isinstance(key, str) or "." in key):
            raise ConfigError(f"{prefix}{key!r}: keys must be strings without '.' to flatten")
        if isinstance(value, Mapping) and value:
            out.update(flatten(value, prefix=f"{prefix}{key}.", strict=strict))
        else:
            out[f"{prefix}{key}"] = value
    return out
