"""Plugin construction shared by every integrator of the project.

A plugin's parameters are the rows of the ``.. pluginparameters::`` table in
its class docstring (Mitsuba's documentation form: `` * - name`` then
`` - |type|`` then `` - description``). ``parameter_table`` reads that table;
``register_integrator`` registers a plugin so that a parameter the plugin did
not read is refused in one line that names it and the table's parameters,
instead of being silently ignored. ``read_number``, ``read_bool`` and
``read_choice`` read one parameter each, refusing a bad value in one line
(``integrator NAME: field 'F': VALUE must be ...``).
"""
import inspect
import math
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


def read_number(props, plugin, field, default, kind=float, lo=None, hi=None, open_lo=False, hint=""):
    """props[field] as a finite ``kind`` in [lo, hi] (or (lo, hi] with ``open_lo``), else one-line InputError
    naming the plugin, the field and the value (booleans and strings are refused, not converted)."""
    value = props.get(field, default)
    try:
        x = kind(value)
        ok = (not isinstance(value, (bool, str)) and math.isfinite(x)
              and (kind is float or float(value) == x))
    except (TypeError, ValueError, OverflowError):
        ok = False
    if ok and lo is not None:
        ok = x > lo if open_lo else x >= lo
    if ok and hi is not None:
        ok = x <= hi
    if not ok:
        what = "an integer" if kind is int else "a finite number"
        rng = ("%s%s" % ("> " if open_lo else ">= ", lo)) if lo is not None else ""
        rng += (" and " if rng else "") + ("<= %s" % hi) if hi is not None else ""
        raise InputError("integrator %s: field '%s': %r must be %s%s%s"
                         % (plugin, field, value, what, " " + rng if rng else "", hint))
    return x


def read_bool(props, plugin, field, default):
    value = props.get(field, default)
    if not isinstance(value, bool):
        raise InputError("integrator %s: field '%s': %r must be a boolean (true or false)" % (plugin, field, value))
    return value


def read_choice(props, plugin, field, default, choices):
    value = props.get(field, default)
    if value not in choices:
        raise InputError("integrator %s: field '%s': %r is not one of %s" % (plugin, field, value, ", ".join(choices)))
    return value
