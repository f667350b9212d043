"""Plugin construction shared by every integrator of the project.

A plugin's parameters are the rows of the ``.. pluginparameters::`` table in
its class docstring (Mitsuba's documentation form: `` * - name`` then
`` - |type|`` then `` - description``). ``parameter_table`` reads that table;
``register_integrator`` registers a plugin so that a parameter the plugin did
not read is refused in one line that names it and the table's parameters,
instead of being silently ignored.
"""
import inspect
import re

import mitsuba as mi

from optical_models.errors import InputError

_ROW = re.compile(r"^\s*\*\s+-\s+(\S+)\s*\n\s+-\s+(\|[^|]+\|[^\n]*)\n\s+-\s+(.*?)(?=^\s*\*\s+-|\Z)", re.M | re.S)


def parameter_table(cls):
    """[(name, type, description)] from the ``.. pluginparameters::`` block of ``cls``'s docstring."""
    doc = inspect.getdoc(cls) or ""
    start = doc.find(".. pluginparameters::")
    if start < 0:
        return []
    block = []
    for line in doc[start:].splitlines()[1:]:
        if line.strip() and not line.startswith(" "):
            break
        block.append(line)
    return [(n, t.strip(), " ".join(d.split())) for n, t, d in _ROW.findall("\n".join(block))]


def checked(cls, props):
    """Construct ``cls(props)``, then refuse any property it left unread."""
    integrator = cls(props)
    unread = [k for k in props.unqueried() if not isinstance(props[k], mi.Object)]
    if unread:
        known = ", ".join(name for name, _, _ in parameter_table(cls)) or "none"
        raise InputError("%s: unknown or inapplicable parameter %s (parameters: %s)"
                         % (props.plugin_name(), ", ".join(repr(k) for k in unread), known))
    return integrator


def register_integrator(name, cls):
    """``mi.register_integrator`` with the unknown-parameter check."""
    mi.register_integrator(name, lambda props: checked(cls, props))
