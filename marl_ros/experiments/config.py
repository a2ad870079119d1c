"""Run configurations: the shipped defaults per domain (`marl_ros/configs/<domain>.yaml`), a
config file merged over them and `--set KEY=VALUE` over that, resolved into the flat run
configuration that `marl_ros.experiments.runs.run_seed` takes; the one `--set` parser (used by
`marl-ros experiment`, `launch` and `learn-offline`); the package versions behind a result."""

from __future__ import annotations

import copy
import importlib.resources
import platform
from collections.abc import Iterable, Mapping
from importlib import metadata
from typing import Any

import yaml

from marl_ros.core.params import ParamSpec
from marl_ros.errors import UserError
from marl_ros.names import ALGOS, DOMAIN_NAMES  # not the learners' and domains' modules: light

RUN_KEYS = ("steps", "eval_every", "eval_episodes", "eval_max_steps", "seeds", "numerics")
#: a run's numerics on the compiled path (`marl_ros.core.fast.sparse`); the Python path of
#: record is always exact. None: exact
NUMERICS = ("exact", "sparse")
#: the keys of a run configuration file (those of the shipped marl_ros/configs/<domain>.yaml)
CONFIG_KEYS = ("default_algo", "domain_params", "features", "run", "learners")
#: the defaults of a Gymnasium env's runs when no domain's are asked for (configs/gym.yaml)
GYM_CONFIG = "gym"


def default_config(domain: str) -> dict[str, Any]:
    """The shipped defaults for `domain` (marl_ros/configs/<domain>.yaml; "gym": those of a
    Gymnasium env)."""
    if domain not in (*DOMAIN_NAMES, GYM_CONFIG):
        raise ValueError(f"unknown domain {domain!r}; valid: {', '.join(DOMAIN_NAMES)}")
    text = (importlib.resources.files("marl_ros") / "configs" / f"{domain}.yaml").read_text()
    return yaml.safe_load(text)


def merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """Recursive dict merge: values of `over` win; nested mappings are merged."""
    out = copy.deepcopy(dict(base))
    for key, value in over.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def resolve_config(
    domain: str | None,
    algo: str | None = None,
    file_config: Mapping[str, Any] | None = None,
    overrides: Mapping[str, Any] | None = None,
    run: Mapping[str, Any] | None = None,
    gym_id: str | None = None,
) -> dict[str, Any]:
    """The flat run configuration `run_seed` takes: domain, domain_params, features, algo, hyper
    (the learner's hyper-parameters), steps, eval_every, eval_episodes, eval_max_steps, seeds.
    With `gym_id` the run is on that Gymnasium env (`gym_id` and `domain` both name it;
    `domain_params` are its make kwargs), with the defaults of `domain` (None: configs/gym.yaml).
    A file's `features` that names another basis replaces the defaults' block, not merges."""
    if domain is None and gym_id is None:
        raise ValueError("a run needs a domain or a Gymnasium id")
    cfg = default_config(GYM_CONFIG if domain is None else domain)
    if file_config:
        check_file_config(file_config)
        named = (file_config.get("features") or {}).get("name")
        if named is not None and named != (cfg.get("features") or {}).get("name", domain):
            cfg["features"] = {}  # the defaults' feature parameters are another basis'
        cfg = merge(cfg, file_config)
    algo = algo or cfg.get("default_algo", "gtd")
    if algo not in ALGOS:
        raise ValueError(f"unknown algo {algo!r}; valid: {', '.join(ALGOS)}")
    hyper = dict(cfg.get("learners", {}).get(algo, {}))
    hyper.update(overrides or {})
    run_cfg = dict(cfg.get("run", {}))
    run_cfg.update({k: v for k, v in (run or {}).items() if v is not None})
    out = {
        "domain": domain,
        "domain_params": dict(cfg.get("domain_params") or {}),
        "features": dict(cfg.get("features") or {}),
        "algo": algo,
        "hyper": hyper,
    }
    for key in RUN_KEYS:
        out[key] = run_cfg.get(key)
    if gym_id is not None:
        out["domain"] = out["gym_id"] = str(gym_id)
    check_run_config(out)
    return out


def _unknown(keys: Iterable[Any], valid: Iterable[str], where: str) -> str:
    """'where: unknown key 'x'; valid: a, b' for the keys not valid, '' when all are."""
    valid = tuple(valid)
    unknown = [k for k in keys if k not in valid]
    if not unknown:
        return ""
    return (f"{where}: unknown key{'s' if len(unknown) > 1 else ''} "
            f"{', '.join(repr(k) for k in unknown)}; valid: {', '.join(valid)}")


def check_file_config(config: Mapping[str, Any], source: str = "the config") -> None:
    """ValueError naming the key (and `source`, e.g. "--config run.yaml") unless `config`, a
    run configuration file's mapping, has only the keys and shapes of the shipped configs:
    `default_algo` (an algo), `domain_params` and `features` (mappings), `run` (a mapping of
    RUN_KEYS) and `learners` (algo: mapping of that learner's hyper-parameters, each in its
    range). A typo would otherwise be ignored without a word and the default used."""
    problem = _unknown(config, CONFIG_KEYS, source)
    if problem:
        raise ValueError(problem)
    if "default_algo" in config and config["default_algo"] not in ALGOS:
        raise ValueError(f"{source}: 'default_algo' must be one of {', '.join(ALGOS)}, got "
                         f"{config['default_algo']!r}")
    shapes = {"domain_params": "a mapping of domain parameters (name: value)",
              "features": "a mapping (name and feature parameters)",
              "run": f"a mapping of {', '.join(RUN_KEYS)}",
              "learners": "a mapping learner: {hyper-parameter: value}"}
    for key, shape in shapes.items():
        value = config.get(key)
        if key in config and not isinstance(value, Mapping) and not (
                value is None and key in ("domain_params", "features")):
            raise ValueError(f"{source}: '{key}' must be {shape}, got {value!r}")
    problem = _unknown(config.get("run") or {}, RUN_KEYS, f"{source}: 'run'")
    if problem:
        raise ValueError(problem)
    _check_learners(config.get("learners") or {}, source)


def _check_learners(learners: Mapping[Any, Any], source: str) -> None:
    """Every `learners.<algo>.<name>` is a hyper-parameter of that algo, in its range."""
    from marl_ros.core.learners import learner_params

    problem = _unknown(learners, ALGOS, f"{source}: 'learners'")
    if problem:
        raise ValueError(problem)
    for algo, hyper in learners.items():
        where = f"{source}: 'learners.{algo}'"
        if not isinstance(hyper, Mapping):
            raise ValueError(f"{where} must be a mapping of hyper-parameters, got {hyper!r}")
        specs = {p.name: p for p in learner_params(algo)}
        problem = _unknown(hyper, specs, where)
        if problem:
            raise ValueError(problem)
        for name, value in hyper.items():
            try:
                specs[name].validate(value)
            except ValueError:
                raise ValueError(f"{source}: 'learners.{algo}.{name}' must be "
                                 f"{specs[name].range_text()}, got {value!r}") from None


def check_run_config(cfg: Mapping[str, Any]) -> None:
    """ValueError naming the setting unless the run lengths are positive integers."""
    for key in ("steps", "eval_every", "eval_episodes", "seeds"):
        value = cfg.get(key)
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"'{key}' must be a positive integer, got {value!r}")
    cap = cfg.get("eval_max_steps")
    if cap is not None and (isinstance(cap, bool) or not isinstance(cap, int) or cap < 1):
        raise ValueError(f"'eval_max_steps' must be a positive integer or null, got {cap!r}")
    numerics = cfg.get("numerics")
    if numerics is not None and numerics not in NUMERICS:
        raise ValueError(f"'numerics' must be one of {', '.join(NUMERICS)} or null, got "
                         f"{numerics!r}")


def set_params(algo: str) -> tuple[ParamSpec, ...]:
    """The hyper-parameters of learner `algo` that `--set` may change: all but `method`, which
    every command takes as its own option."""
    from marl_ros.core.learners import learner_params

    return tuple(p for p in learner_params(algo) if p.name != "method")


def parse_sets(
    items: Iterable[str], params: Iterable[ParamSpec] | None = None
) -> dict[str, Any]:
    """`--set KEY=VALUE` items as {KEY: the VALUE read as YAML}, later items winning. With
    `params` (e.g. `set_params(algo)`), KEY must be one of them and VALUE in its range. A
    bad item is a UserError naming it, e.g. "--set alpha=abc: alpha must be a number in (0,
    inf)". The values are returned as YAML read them (the learner converts them)."""
    known = None if params is None else {p.name: p for p in params}
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise UserError(f"--set needs KEY=VALUE, got {item!r}")
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError:
            raise UserError(f"--set {item}: {text!r} is not a YAML value") from None
        if known is not None:
            if key not in known:
                raise UserError(f"--set {item}: unknown key {key!r}; valid: "
                                f"{', '.join(known)}")
            try:
                known[key].validate(value)
            except ValueError:
                raise UserError(f"--set {item}: {key} must be {known[key].range_text()}, "
                                f"got {value!r}") from None
        out[key] = value
    return out


def package_versions() -> dict[str, str]:
    """Python's version and those of the packages behind a result (recorded with it)."""
    out = {"python": platform.python_version()}
    for name in ("marl_ros", "numpy", "scipy", "matplotlib", "pyyaml", "tqdm", "threadpoolctl"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out
