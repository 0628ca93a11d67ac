"""YAML configuration files with `inherit_from`, `--set a.b=c` overrides, validation and dumping.

Errors name the key and the file that set it: an unknown or misspelled key is reported against the
file it appears in (with a suggestion), a bad value against the file (or `--set`) that gave it.
"""

from __future__ import annotations

import copy
import difflib
import logging
from importlib import resources
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ValidationError

from cokoslam.config.schema import CokoConfig
from cokoslam.errors import ConfigError

log = logging.getLogger(__name__)

INHERIT_KEY = "inherit_from"
_MAX_INHERIT_DEPTH = 16

# Keys that configs once had and that nothing reads any more: an old file (a run folder's config.yaml)
# still loads, with one warning line naming the key, the file and why it went.
REMOVED_KEYS = {
    "transport.endpoint": "the server's endpoint is `coko server --listen` and `coko agent --connect`",
    "merge.use_keyframe_images": "never implemented: the server refines against renders of each submap at its keyframes (merge.refine_targets)",
}


def shipped_configs_dir() -> Path:
    """Folder of the configs that ship inside the package (synthetic, replica_multiagent, ...)."""
    return Path(str(resources.files("cokoslam") / "configs"))


def shipped_config_names() -> list[str]:
    return sorted(p.stem for p in shipped_configs_dir().glob("*.yaml"))


def resolve_config_path(name_or_path: str | Path) -> Path:
    """A path to an existing YAML file, or the name of a shipped config (`synthetic`, `tum`, ...)."""
    path = Path(name_or_path)
    if path.is_file():
        return path.resolve()
    shipped = shipped_configs_dir() / f"{name_or_path}.yaml"
    if path.suffix == "" and shipped.is_file():
        return shipped
    raise ConfigError(
        f"{name_or_path}: no such config file and no shipped config of that name "
        f"(shipped: {', '.join(shipped_config_names())})"
    )


def _read_yaml(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from exc
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{path}:{where} invalid YAML ({getattr(exc, 'problem', exc)})") from exc
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping of sections, got {type(data).__name__}")
    return data


def _check_keys(data: dict[str, Any], model: type[BaseModel], where: str, prefix: str = "") -> None:
    """Reject keys the schema does not know, naming the dotted key and the file, with a suggestion;
    drop `REMOVED_KEYS` with a warning."""
    fields = model.model_fields
    for key, value in list(data.items()):
        dotted = f"{prefix}{key}"
        if key == INHERIT_KEY and not prefix:
            continue
        if dotted in REMOVED_KEYS:
            log.warning("%s: '%s' is no longer a setting (%s); ignored", where, dotted, REMOVED_KEYS[dotted])
            del data[key]
            continue
        if key not in fields:
            close = difflib.get_close_matches(str(key), list(fields), n=1)
            hint = f" (did you mean '{prefix}{close[0]}'?)" if close else ""
            raise ConfigError(f"{where}: unknown key '{dotted}'{hint}")
        annotation = fields[key].annotation
        if isinstance(annotation, type) and issubclass(annotation, BaseModel):
            if not isinstance(value, dict):
                raise ConfigError(f"{where}: '{dotted}' must be a mapping of settings, got {value!r}")
            _check_keys(value, annotation, where, prefix=f"{dotted}.")


def _deep_merge(base: dict, override: dict, provenance: dict[str, str], source: str, prefix: str = "") -> dict:
    out = copy.deepcopy(base)
    for key, value in override.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value, provenance, source, prefix=f"{dotted}.")
        else:
            out[key] = copy.deepcopy(value)
            _record(provenance, dotted, value, source)
    return out


def _record(provenance: dict[str, str], dotted: str, value: Any, source: str) -> None:
    provenance[dotted] = source
    if isinstance(value, dict):
        for k, v in value.items():
            _record(provenance, f"{dotted}.{k}", v, source)


def _load_file(path: Path, provenance: dict[str, str], chain: tuple[Path, ...]) -> dict[str, Any]:
    if path in chain:
        raise ConfigError(f"{path}: inherit_from cycle ({' -> '.join(str(p) for p in chain + (path,))})")
    if len(chain) > _MAX_INHERIT_DEPTH:
        raise ConfigError(f"{path}: inherit_from chain deeper than {_MAX_INHERIT_DEPTH}")
    data = _read_yaml(path)
    _check_keys(data, CokoConfig, str(path))
    merged: dict[str, Any] = {}
    parents = data.get(INHERIT_KEY)
    if parents is not None:
        parents = [parents] if isinstance(parents, str) else parents
        if not isinstance(parents, list) or not all(isinstance(p, str) for p in parents):
            raise ConfigError(f"{path}: inherit_from must be a file name or a list of file names")
        for parent in parents:
            parent_path = (path.parent / parent).resolve()
            if not parent_path.is_file():
                raise ConfigError(f"{path}: inherit_from '{parent}' not found (looked at {parent_path})")
            merged = _deep_merge(merged, _load_file(parent_path, provenance, chain + (path,)), {}, "")
    own = {k: v for k, v in data.items() if k != INHERIT_KEY}
    return _deep_merge(merged, own, provenance, str(path))


def parse_override(text: str) -> tuple[str, Any]:
    """`a.b=c` -> ("a.b", yaml value of c). Values are YAML: `agents=[0]`, `x=null`, `y=1e-3`."""
    if "=" not in text:
        raise ConfigError(f"--set {text}: expected KEY=VALUE, e.g. --set tracking.iterations=30")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"--set {text}: empty key")
    try:
        value = yaml.safe_load(raw) if raw.strip() else None
    except yaml.YAMLError as exc:
        raise ConfigError(f"--set {text}: value is not valid YAML ({exc})") from exc
    return key, value


def _nest(dotted: str, value: Any) -> dict[str, Any]:
    out: dict[str, Any] = value
    for part in reversed(dotted.split(".")):
        out = {part: out}
    return out


def load_config(source: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()) -> CokoConfig:
    """Resolve a config: shipped name or YAML path (with inherit_from), then `--set` overrides."""
    provenance: dict[str, str] = {}
    data: dict[str, Any] = {}
    if source is not None:
        data = _load_file(resolve_config_path(source), provenance, ())
    for text in overrides:
        key, value = parse_override(text)
        nested = _nest(key, value)
        _check_keys(nested, CokoConfig, f"--set {text}")
        data = _deep_merge(data, nested, provenance, f"--set {text}")
    try:
        return CokoConfig.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        dotted = ".".join(str(p) for p in err["loc"])
        where = _source_of(dotted, provenance) or "config"
        raise ConfigError(f"{where}: '{dotted}': {err['msg']} (got {err.get('input')!r})") from exc


def _source_of(dotted: str, provenance: dict[str, str]) -> str | None:
    parts = dotted.split(".")
    for n in range(len(parts), 0, -1):
        src = provenance.get(".".join(parts[:n]))
        if src:
            return src
    return None


def config_to_dict(cfg: CokoConfig) -> dict[str, Any]:
    return cfg.model_dump(mode="json")


def dump_config(cfg: CokoConfig, path: Path | None = None) -> str:
    """The resolved config as YAML (every key, defaults included); also written to `path` if given."""
    text = yaml.safe_dump(config_to_dict(cfg), sort_keys=False, default_flow_style=None)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return text
