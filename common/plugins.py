"""Plugins: the strategies, policies, codecs and runtimes installed here, by entry point.

A distribution adds one by naming a spec object in an entry-point group (pyproject.toml):

    [project.entry-points."dvla.strategies"]
    krum = "dvla_krum:PLUGIN"

The spec is light (a pydantic config model and the names of what builds the heavy parts),
so the server and every site load every spec to assemble the experiment schema
(``common/config.py``), while a part is imported only by the process that builds it: a
server never imports a policy, a site never imports a server-only strategy. decent-vla's
own kinds register through the same table (``common/builtin_plugins.py``); none is
special. Like lerobot's registries, a duplicate name is refused and every error names
the installed choices.
"""

from __future__ import annotations

import functools
import importlib
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from importlib.metadata import EntryPoint, entry_points
from typing import Any, Literal

from pydantic import BaseModel

Kind = Literal["strategy", "policy", "codec", "runtime"]
# Kind -> its entry-point group, in the order `decent-vla plugins` lists them.
GROUPS: dict[Kind, str] = {
    "strategy": "dvla.strategies",
    "policy": "dvla.policies",
    "codec": "dvla.codecs",
    "runtime": "dvla.runtimes",
}
ConfigKeyType = type[float] | type[int] | type[str]


class PluginError(ValueError):
    """A plugin that cannot be loaded or used; the message names the installed ones."""


def _config_name(config: type[BaseModel]) -> str:
    f = config.model_fields.get("name")
    if f is None or not isinstance(f.default, str):
        raise PluginError(
            f"{config.__qualname__} has no `name` field with a default: a plugin's config "
            "model spells its YAML name as `name: Literal['...'] = '...'`"
        )
    return f.default


@dataclass(frozen=True)
class StrategyPlugin:
    """An aggregation strategy: ``fl.strategy`` in the experiment file."""

    # The pydantic model of its YAML section; its ``name`` default is the YAML spelling.
    config: type[BaseModel]
    # "module:callable" taking the config and returning a server/strategy.py Strategy.
    server: str
    # The keys its ``configure_round`` sends to the sites, with their value types: the
    # server refuses to open a round with any other, a site refuses a plan with one it
    # does not know (common/round_config.py).
    site_keys: Mapping[str, ConfigKeyType] = field(default_factory=dict)
    # The site's part (None: none): "module:callable" (cfg, backend, *, site_id,
    # state_dir) -> a PolicyBackend that wraps the site's backend (client/backend.py),
    # built by the site for every experiment run with this strategy.
    site: str | None = None
    # Tensors the strategy adds to the federated scope, after the policy's: a callable
    # (Manifest) -> Manifest (common/tensors.py) of the whole scope. They start at zero
    # (the server checks a registrant's initial digest with them), are broadcast with the
    # model and folded by the strategy (SCAFFOLD's control variates). None: none.
    scope: Callable[[Any], Any] | None = None
    # How `decent-vla report` labels a run (None: the name).
    label: Callable[[Any], str] | None = None
    # It reads every site's update (BlockUpdates.stack), not only their weighted mean:
    # refused with secure aggregation (the server learns only the sum) and with
    # differential privacy (the noise bounds the sum's sensitivity, not such a rule's).
    single_updates: bool = False
    kind: Kind = "strategy"

    @property
    def name(self) -> str:
        return _config_name(self.config)


@dataclass(frozen=True)
class PolicyPlugin:
    """A policy backend: ``backend`` in the experiment file."""

    config: type[BaseModel]
    # "module:callable" (exp, *, site_id, data, state_dir) -> client/backend.py PolicyBackend.
    build: str
    kind: Kind = "policy"

    @property
    def name(self) -> str:
        return _config_name(self.config)


# The scopes every lerobot policy has; "lora" too for one that names LoRA targets.
LEROBOT_SCOPES = ("full", "action_head", "backbone")


@dataclass(frozen=True)
class LerobotPolicyPlugin:
    """A lerobot policy the lerobot backend federates: ``backend.policy`` (registered in
    ``dvla.policies`` beside the backends, so the two share one namespace)."""

    # lerobot's config ``type`` (``@PreTrainedConfig.register_subclass``).
    name: str
    # State-dict prefixes of the action head (expert + action/state/time projections)
    # and of the backbone: the scopes action_head and backbone.
    action_head: tuple[str, ...]
    backbone: tuple[str, ...]
    # Parameters no loss ever reaches (pi0.5's two LM heads): frozen, never federated.
    unused: tuple[str, ...] = ()
    # Default LoRA target module names (peft ``target_modules``); () refuses scope lora.
    lora_targets: tuple[str, ...] = ()
    # Only modules under this prefix get adapters (None: the whole policy).
    lora_within: str | None = None
    # Modules trained full-rank next to the adapters in the LoRA scope.
    lora_full_rank: tuple[str, ...] = ()
    # (scope, outside_scope) -> the PreTrainedConfig fields that make the policy train
    # what the scope needs (None: none).
    config_overrides: Callable[[str, str], Mapping[str, Any]] | None = None
    # Hub id of its public base checkpoint: backend.pretrained left out (None: required).
    base_checkpoint: str | None = None
    # "module:callable" (out_dir: Path, dataset: Path) -> Path writing a tiny offline
    # stand-in for `decent-vla make-tiny` and the tests (None: none).
    tiny: str | None = None
    kind: Kind = "policy"

    @property
    def scopes(self) -> tuple[str, ...]:
        return (*LEROBOT_SCOPES, "lora") if self.lora_targets else LEROBOT_SCOPES

    def check_scope(self, scope: str) -> None:
        if scope not in self.scopes:
            why = " (it names no LoRA targets)" if scope == "lora" else ""
            raise PluginError(
                f"the {self.name} policy has no scope {scope!r}{why}; "
                f"valid: {', '.join(self.scopes)}"
            )


@dataclass(frozen=True)
class CodecPlugin:
    """A delta codec: how a scope's float32 values become wire elements and back
    (``transfer.delta_codec`` and ``transfer.broadcast_codec``)."""

    # The pydantic model of its YAML section; its ``name`` default is the YAML spelling.
    config: type[BaseModel]
    # The element type on the wire (common/streams.py WireDType): bfloat16 for the
    # lossless codec, uint8 for a lossy codec's records.
    wire_dtype: str
    # Lossless: decode(encode(x)) is what the fp32 master folds, bit for bit.
    lossless: bool
    # "module:callable" taking the config and returning a common/delta_codecs.py
    # BlockCodec (None: the lossless bfloat16 path).
    build: str | None = None
    title: str = ""
    kind: Kind = "codec"

    @property
    def name(self) -> str:
        return _config_name(self.config)


@dataclass(frozen=True)
class RuntimePlugin:
    """Who carries the rounds: ``fl.execution`` in the experiment file."""

    name: str
    title: str
    # The top-level package it needs (None: part of the distribution that registers it),
    # looked up, not imported, before a run starts (require_runtime).
    module: str | None = None
    # The ways it runs (fl.runtime_mode), the first the default; () for decent-vla's own
    # daemons, which take no mode.
    modes: tuple[str, ...] = ()
    # The module `decent-vla run` starts as `python -m MODULE MODE --out RUN ...`, which
    # runs the server and the sites itself; None: the launcher starts dvla-server and,
    # with sites_local, its dvla-client daemons.
    launch: str | None = None
    sites_local: bool = True
    # The extra that installs it (the install hint of a refusal).
    extra: str | None = None
    kind: Kind = "runtime"


Spec = StrategyPlugin | PolicyPlugin | LerobotPolicyPlugin | CodecPlugin | RuntimePlugin
# Kind -> the spec types its group may hold.
_SPEC_TYPES: dict[Kind, tuple[type, ...]] = {
    "strategy": (StrategyPlugin,),
    "policy": (PolicyPlugin, LerobotPolicyPlugin),
    "codec": (CodecPlugin,),
    "runtime": (RuntimePlugin,),
}


@dataclass(frozen=True)
class Plugin:
    """One installed plugin: its spec and the distribution that registered it."""

    kind: Kind
    name: str
    spec: Any
    distribution: str
    version: str
    entry_point: str  # "module:attr", as the distribution declares it

    def record(self) -> dict[str, str]:
        """What a run directory, rounds.jsonl and a site's registration record of it."""
        return {
            "kind": self.kind,
            "name": self.name,
            "distribution": self.distribution,
            "version": self.version,
        }


def _load(kind: Kind, ep: EntryPoint) -> Plugin:
    dist = ep.dist
    where = f"entry point {ep.name!r} of group {ep.group!r}" + (
        f" (distribution {dist.name} {dist.version})" if dist is not None else ""
    )
    try:
        spec: Any = ep.load()
    except Exception as err:  # a broken plugin names itself, not a bare traceback
        raise PluginError(f"{where} does not load: {type(err).__name__}: {err}") from err
    want = _SPEC_TYPES[kind]
    if not isinstance(spec, want):
        wanted = " or ".join(t.__name__ for t in want)
        raise PluginError(f"{where} is a {type(spec).__name__}; a {kind} is a {wanted}")
    name: str = getattr(spec, "name", "")
    if name != ep.name:
        raise PluginError(f"{where} names its plugin {name!r}; the two must agree")
    return Plugin(
        kind=kind,
        name=ep.name,
        spec=spec,
        distribution=dist.name if dist is not None else "?",
        version=dist.version if dist is not None else "?",
        entry_point=ep.value,
    )


@dataclass(frozen=True)
class Registry:
    plugins: tuple[Plugin, ...]

    def of(self, kind: Kind) -> tuple[Plugin, ...]:
        return tuple(p for p in self.plugins if p.kind == kind)

    def names(self, kind: Kind) -> tuple[str, ...]:
        return tuple(p.name for p in self.of(kind))

    def find(self, kind: Kind, name: object) -> Plugin | None:
        """The installed ``kind`` named ``name``; None when none is."""
        return next((p for p in self.of(kind) if p.name == name), None)

    def get(self, kind: Kind, name: str) -> Plugin:
        found = self.find(kind, name)
        if found is not None:
            return found
        raise PluginError(
            f"no {kind} named {name!r} is installed; installed: {', '.join(self.names(kind))}"
        )

    def __iter__(self) -> Iterator[Plugin]:
        return iter(self.plugins)


def _dedupe(eps: list[EntryPoint]) -> list[EntryPoint]:
    # One distribution seen twice on sys.path (an editable install beside its build/)
    # lists its entry points twice; the same value from the same distribution is one.
    seen: dict[tuple[str, str, str], EntryPoint] = {}
    for ep in eps:
        key = (ep.name, ep.value, ep.dist.name if ep.dist is not None else "")
        seen.setdefault(key, ep)
    return list(seen.values())


def discover() -> Registry:
    """Every plugin installed in this environment, loaded now (uncached)."""
    found: list[Plugin] = []
    for kind, group in GROUPS.items():
        by_name: dict[str, Plugin] = {}
        for ep in _dedupe(list(entry_points(group=group))):
            plugin = _load(kind, ep)
            other = by_name.get(plugin.name)
            if other is not None:
                raise PluginError(
                    f"two distributions register the {kind} {plugin.name!r}: "
                    f"{other.distribution} ({other.entry_point}) and "
                    f"{plugin.distribution} ({plugin.entry_point}); uninstall one"
                )
            by_name[plugin.name] = plugin
        # By name: the order of the schema's choices and of every list of valid names,
        # whichever distribution a plugin comes from.
        found += sorted(by_name.values(), key=lambda p: p.name)
    return Registry(tuple(found))


@functools.cache
def registry() -> Registry:
    """The installed plugins, discovered once per process."""
    return discover()


def resolve(target: str) -> Any:
    """The object ``"package.module:attr.attr"`` names, imported now."""
    module, _, attr = target.partition(":")
    obj: Any = importlib.import_module(module)
    for part in attr.split(".") if attr else ():
        obj = getattr(obj, part)
    return obj


def strategy(name: str) -> StrategyPlugin:
    spec: StrategyPlugin = registry().get("strategy", name).spec
    return spec


def runtime(name: str) -> RuntimePlugin:
    spec: RuntimePlugin = registry().get("runtime", name).spec
    return spec


def lerobot_policies() -> tuple[LerobotPolicyPlugin, ...]:
    """The installed lerobot policies (``backend.policy``), by name."""
    return tuple(p.spec for p in registry().of("policy") if isinstance(p.spec, LerobotPolicyPlugin))


def lerobot_policy(name: str) -> LerobotPolicyPlugin | None:
    """The installed lerobot policy ``name`` (None: none is)."""
    return next((s for s in lerobot_policies() if s.name == name), None)


def used_by(exp: Any, *, runtime: bool = True) -> tuple[Plugin, ...]:
    """The plugins an experiment (a common/config.py ExperimentConfig) runs with: its
    strategy, policy backend (and the lerobot policy it federates), delta codec, and
    (``runtime``) what carries its rounds."""
    reg = registry()
    used = [
        reg.get("strategy", exp.fl.strategy.name),
        reg.get("policy", exp.backend.name),
    ]
    lerobot_policy = getattr(exp.backend, "policy", None)  # the lerobot backend's
    if isinstance(lerobot_policy, str):
        used.append(reg.get("policy", lerobot_policy))
    used.append(reg.get("codec", exp.transfer.delta_codec.name))
    if exp.transfer.broadcast_codec.name != exp.transfer.delta_codec.name:
        used.append(reg.get("codec", exp.transfer.broadcast_codec.name))
    if runtime:
        used.append(reg.get("runtime", exp.fl.execution))
    return tuple(used)


def used_records(exp: Any, *, runtime: bool = True) -> list[dict[str, str]]:
    """``used_by`` as a run directory's plugins.json and rounds.jsonl record it."""
    return [p.record() for p in used_by(exp, runtime=runtime)]


_CODECS: dict[str, Any] = {}


def build_codec(config: BaseModel) -> Any:
    """The BlockCodec (common/delta_codecs.py) a codec config builds, or None for the
    lossless bfloat16 path; one per distinct config."""
    name = getattr(config, "name", "bf16")
    if name == "bf16":
        return None
    key = config.model_dump_json()
    codec = _CODECS.get(key)
    if codec is None:
        spec = registry().get("codec", name).spec
        if spec.build is None:
            return None
        codec = _CODECS[key] = resolve(spec.build)(config)
    return codec
