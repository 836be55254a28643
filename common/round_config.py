"""A round's site configuration: what the strategy asks of the sites' local training.

Flower's strategies hand each client a per-round config dict (``configure_fit``); so do
ours (``Strategy.configure_round``), and the core contract of a strategy carries no
knob of one of them. Flower's dict has a weakness this one closes: a client silently
ignores a key it does not know (FedProx's ``proximal_mu`` on a client that never reads
it trains plain FedAvg). Every key a site may receive is declared, with its type, by the
strategy plugin that sends it (``StrategyPlugin.site_keys``, common/plugins.py), and both
ends check against that declaration: the server refuses to open a round whose
configuration has another key, and a site refuses a plan with a key its installed
strategy does not declare, so a site of an older version fails loudly instead of
training without the knob.
"""

from __future__ import annotations

from collections.abc import Mapping

from dvla.common import plugins

ConfigValue = float | int | str


def site_config_keys(strategy: str | None = None) -> dict[str, type]:
    """The keys strategy ``strategy`` declares (None: every installed strategy's), each
    with the type of its value."""
    reg = plugins.registry()
    declaring = reg.of("strategy") if strategy is None else (reg.get("strategy", strategy),)
    keys: dict[str, type] = {}
    for p in declaring:
        keys.update(p.spec.site_keys)
    return keys


def check_round_config(
    config: Mapping[str, object], strategy: str | None = None
) -> dict[str, ConfigValue]:
    """``config`` with every key one that strategy ``strategy`` declares (None: any
    installed strategy) and every value of its key's type (an int is a valid float);
    ValueError names what is wrong and what is valid."""
    known = site_config_keys(strategy)
    out: dict[str, ConfigValue] = {}
    for key, value in config.items():
        want = known.get(key)
        if want is None:
            whose = "this version" if strategy is None else f"strategy {strategy!r}"
            raise ValueError(
                f"round configuration key {key!r} is unknown to {whose}; valid: {sorted(known)}"
            )
        if isinstance(value, bool) or not isinstance(value, int | float | str):
            raise ValueError(f"round configuration {key!r} is {value!r}; want a {want.__name__}")
        if want is float and isinstance(value, int | float):
            out[key] = float(value)
        elif isinstance(value, want):
            out[key] = value
        else:
            raise ValueError(f"round configuration {key!r} is {value!r}; want a {want.__name__}")
    return out
