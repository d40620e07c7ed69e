"""Finding a condition's controller by name: the built-ins and the ``fesexo.controllers`` entry
points that installed packages register (docs/controllers.md)."""

from __future__ import annotations

import difflib
from importlib.metadata import EntryPoint, entry_points

from fesexo.control.interface import Controller
from fesexo.errors import ConfigError
from fesexo.protocol import Condition, Protocol
from fesexo.trial.controllers import MPC, PD, DelayAwareMPCController

ENTRY_POINT_GROUP = "fesexo.controllers"
BUILTIN: dict[str, type[Controller]] = {"pd": PD, "mpc": MPC, "mpc-da": DelayAwareMPCController}


def _plugins() -> dict[str, EntryPoint]:
    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def installed() -> dict[str, str]:
    """Every controller name that can be used, with where it comes from."""
    found = {name: "fesexo (built in)" for name in BUILTIN}
    for name, ep in sorted(_plugins().items()):
        if name not in BUILTIN:
            found[name] = f"{ep.dist.name if ep.dist else 'an installed package'} ({ep.value})"
    return found


def controller_class(condition: Condition) -> type[Controller]:
    """The controller a condition names (ConfigError naming the condition if none is installed)."""
    name = condition.controller
    if name in BUILTIN:
        return BUILTIN[name]
    plugins = _plugins()
    where = f"conditions.{condition.name}.controller"
    if name not in plugins:
        close = difflib.get_close_matches(name, [*BUILTIN, *plugins], n=1)
        raise ConfigError(
            f'{where} = "{name}": no such controller is installed'
            + (f" (did you mean {close[0]}?)" if close else ""),
            hint=f"install the package that provides it, or use one of {', '.join(installed())} "
            "(`fesexo protocol controllers` lists them)",
        )
    try:
        found = plugins[name].load()
    except Exception as exc:  # a broken plug-in: say which, keep the cause
        raise ConfigError(
            f'{where} = "{name}": the controller\'s package fails to import ({type(exc).__name__}: {exc})',
            hint=f"fix or reinstall the package that registers {plugins[name].value}",
        ) from exc
    if not (isinstance(found, type) and issubclass(found, Controller)):
        raise ConfigError(
            f'{where} = "{name}": {plugins[name].value} is not a fesexo.control.Controller subclass',
            hint="register a class that derives from fesexo.control.Controller",
        )
    return found


def check_controllers(protocol: Protocol) -> dict[str, type[Controller]]:
    """Every declared condition's controller, found and its params checked, before a session starts."""
    out = {}
    for condition in protocol.conditions.values():
        cls = controller_class(condition)
        try:
            cls.check_params(condition.params)
        except ValueError as exc:
            raise ConfigError(
                f"{protocol.path}: conditions.{condition.name}.params: {condition.controller} {exc}",
                hint=f"correct [conditions.{condition.name}.params] in {protocol.path.name}",
            ) from exc
        out[condition.name] = cls
    return out
