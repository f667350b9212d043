"""docs/plugins.md from the plugin class docstrings: ``python -m optical_models.app.plugin_docs``.

A plugin is a class of ``integrators`` or ``optical_models.plugins`` whose own docstring starts
with a title ending in its registered name, ``Title (``name``)`` (Mitsuba's form). Each becomes a
section: the title, the ``.. pluginparameters::`` table (read with
``integrators.params.parameter_table``) as a markdown table, and the prose that follows
(the equation, what is estimated, where it fails). ``--check`` exits 1 if the file is stale
(``tests/test_docs.py`` does the same).
"""
import argparse
import importlib
import inspect
import pathlib
import pkgutil
import re
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]
OUT = ROOT / "docs" / "plugins.md"
PACKAGES = ("integrators", "optical_models.plugins")
_TITLE = re.compile(r"^(.*\S)\s+\(``([\w.]+)``\)\s*$")


def plugins():
    """[(name, title, cls)] of every plugin class: the models in ``MODELS`` order (Max's ladder), then the rest."""
    from optical_models.io.scenes import MODELS
    order = list(MODELS)
    found = []
    for package in PACKAGES:
        pkg = importlib.import_module(package)
        for info in sorted(pkgutil.iter_modules(pkg.__path__), key=lambda m: m.name):
            module = importlib.import_module("%s.%s" % (package, info.name))
            for _, cls in inspect.getmembers(module, inspect.isclass):
                doc = cls.__dict__.get("__doc__")
                match = _TITLE.match(inspect.cleandoc(doc).splitlines()[0]) if doc else None
                if cls.__module__ == module.__name__ and match:
                    rank = order.index(match[2]) if match[2] in order else len(order)
                    found.append((rank, module.__name__, inspect.getsourcelines(cls)[1], match[2], match[1], cls))
    return [(name, title, cls) for _, _, _, name, title, cls in sorted(found, key=lambda f: f[:3])]


def _markdown(text):
    return text.replace("``", "`")


def _sections(cls):
    """(table block lines, prose lines) of the class docstring."""
    lines = inspect.cleandoc(cls.__dict__["__doc__"]).splitlines()[1:]
    start = next((i for i, ln in enumerate(lines) if ln.strip() == ".. pluginparameters::"), None)
    if start is None:
        return [], lines
    end = next((i for i in range(start + 1, len(lines)) if lines[i].strip() and not lines[i].startswith(" ")),
               len(lines))
    return lines[start + 1:end], lines[end:]


def render():
    """The text of docs/plugins.md."""
    from integrators.params import parameter_table
    out = ["# Plugins", "",
           "Generated from the plugin class docstrings by `python -m optical_models.app.plugin_docs`;",
           "do not edit (`tests/test_docs.py` checks that it is current). Each plugin is registered",
           "under its name and refuses, in one line, a parameter its table does not list.", ""]
    for name, title, cls in plugins():
        block, prose = _sections(cls)
        out += ["## `%s`: %s" % (name, _markdown(title)), "",
                "`%s.%s` (%s)" % (cls.__module__, cls.__name__,
                                  pathlib.Path(inspect.getsourcefile(cls)).resolve().relative_to(ROOT)), ""]
        rows = parameter_table(cls)
        if rows:
            out += ["| Parameter | Type | Description |", "|---|---|---|"]
            out += ["| `%s` | %s | %s |" % (n, t.replace("|", "").replace(" , ", ", "),
                                             _markdown(d).replace("|", "\\|")) for n, t, d in rows]
        else:
            out += [_markdown(" ".join(" ".join(block).split())) or "(no parameter table)"]
        text = "\n".join(ln.strip() and ln or "" for ln in prose).strip()
        out += ["", _markdown(text), ""] if text else [""]
    return "\n".join(out).rstrip() + "\n"


def main(argv=None):
    import optical_models as om
    parser = argparse.ArgumentParser(prog="python -m optical_models.app.plugin_docs", description=__doc__.split("\n")[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if %s is not current" % OUT.name)
    args = parser.parse_args(argv)
    om.use()
    text = render()
    if args.check:
        current = OUT.read_text(encoding="utf-8") if OUT.is_file() else ""
        print("%s is %s" % (OUT, "current" if current == text else "stale: regenerate it"))
        return 0 if current == text else 1
    from optical_models.io.files import atomic_write_text
    OUT.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(OUT, text)
    print("wrote %s (%d plugins)" % (OUT, len(plugins())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
