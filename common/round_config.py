"""A round's site configuration: what the strategy asks of the sites' local training.

Flower's strategies hand each client a per-round config dict (``configure_fit``); so do
ours (``Strategy.configure_round``), and the core contract of a strategy carries no
knob of one of them. Flower's dict has a weakness this one closes: a client silently
ignores a key it does not know (FedProx's ``proximal_mu`` on a client that never reads
it trains plain FedAvg). Every key a site may receive is declared below with its type,
and both ends check against the table: the server refuses to open a round whose
configuration has another key, and a site refuses a plan with a key it does not know,
so a site of an older version fails loudly instead of training without the knob.
"""

from __future__ import annotations

from collections.abc import Mapping

ConfigValue = float | int | str

# key -> the type of its value.
SITE_CONFIG_KEYS: dict[str, type] = {
    # FedProx (Li et al. 2020, eq. 2): the site adds mu/2 ||theta - theta_global||^2 to its
    # local loss. Only sent to a site whose backend supports_proximal.
    "proximal_mu": float,
}


def check_round_config(config: Mapping[str, object]) -> dict[str, ConfigValue]:
    """``config`` with every key known and every value of its key's type (an int is a
    valid float); ValueError names what is wrong and what is valid."""
    out: dict[str, ConfigValue] = {}
    for key, value in config.items():
        want = SITE_CONFIG_KEYS.get(key)
        if want is None:
            raise ValueError(
                f"round configuration key {key!r} is unknown to this version; "
                f"valid: {sorted(SITE_CONFIG_KEYS)}"
            )
        if isinstance(value, bool) or not isinstance(value, int | float | str):
            raise ValueError(f"round configuration {key!r} is {value!r}; want a {want.__name__}")
        if want is float and isinstance(value, int | float):
            out[key] = float(value)
        elif isinstance(value, want):
            out[key] = value  # type: ignore[assignment]
        else:
            raise ValueError(f"round configuration {key!r} is {value!r}; want a {want.__name__}")
    return out
