"""The learner node's per-domain defaults: with a hyper-parameter or the features not given,
the learner uses the recommended configuration of the sim's domain
(`marl_ros/configs/<domain>.yaml`, the one `marl-ros launch` and `marl-ros experiment` use),
chosen from the domain that the sim names in its `sim_info`. Given values win; a domain
without a shipped configuration (a sim of your own) gets the node's defaults.

Pure Python (no ROS import): the node passes in what it was given and logs `summary()`.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from marl_ros.core.params import ParamSpec
from marl_ros.experiments.config import default_config
from marl_ros.sims import DOMAIN_NAMES

GIVEN = "given"
NODE_DEFAULT = "node default"


def config_source(domain: str) -> str:
    """How the log names the configuration of `domain`."""
    return f"configs/{domain}.yaml"


@dataclass
class LearnerSettings:
    """What the learner is built with, and where each value came from (`sources`: by name,
    GIVEN, NODE_DEFAULT or `config_source(domain)`)."""

    hyper: dict[str, Any]
    features: str
    features_params: dict[str, Any]
    sources: dict[str, str] = field(default_factory=dict)

    def summary(self) -> str:
        """'from configs/helicopter.yaml: alpha 0.01, ...; given: ...; node defaults: ...'."""
        values = {**self.hyper, "features": self.features,
                  "features_params": self.features_params}
        groups: dict[str, list[str]] = {}
        for name, source in self.sources.items():
            groups.setdefault(source, []).append(f"{name} {_shown(values[name])}")
        order = sorted(groups, key=lambda s: (s == NODE_DEFAULT, s == GIVEN, s))
        return "; ".join(f"{'from ' if s not in (GIVEN, NODE_DEFAULT) else ''}"
                         f"{s if s != NODE_DEFAULT else 'node defaults'}: {', '.join(groups[s])}"
                         for s in order)


def _shown(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def learner_settings(domain: str | None, algo: str, specs: Sequence[ParamSpec],
                     declared: Mapping[str, Any], given: Collection[str], features: str,
                     features_params: Mapping[str, Any], feature_names: Collection[str]) -> \
        LearnerSettings:
    """The hyper-parameters (`specs`, declared values `declared`) and the features for a
    learner `algo` next to a sim of `domain` (None: unknown), given the names set explicitly
    (`given`). `features` 'auto' is the configuration's basis, else the domain's own
    (`feature_names`), else 'rbf'; the configuration's feature parameters apply to its basis
    when `features_params` was not given. ValueError if the configuration holds a bad value."""
    config = default_config(domain) if domain in DOMAIN_NAMES else {}
    source = config_source(domain) if config else NODE_DEFAULT
    recommended = dict((config.get("learners") or {}).get(algo) or {})
    hyper, sources = {}, {}
    for spec in specs:
        name = spec.name
        if name in given or name not in recommended:
            hyper[name] = declared[name]
            sources[name] = GIVEN if name in given else NODE_DEFAULT
        else:
            hyper[name] = spec.validate(recommended[name])
            sources[name] = source
    block = dict(config.get("features") or {})
    config_basis = block.pop("name", domain if domain in feature_names else "rbf")
    name = features
    sources["features"] = GIVEN if "features" in given else NODE_DEFAULT
    if features == "auto":
        name = config_basis if config else (domain if domain in feature_names else "rbf")
        sources["features"] = source
    params = dict(features_params)
    sources["features_params"] = GIVEN if "features_params" in given else NODE_DEFAULT
    if "features_params" not in given and config and name == config_basis and block:
        params = block
        sources["features_params"] = source
    return LearnerSettings(hyper, name, params, sources)
