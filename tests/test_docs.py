"""docs/: plugins.md is what the plugin docstrings generate, and architecture.md names every module."""
import pathlib

from optical_models.app import plugin_docs

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_plugins_md_is_current():
    """Regenerate with: python -m optical_models.app.plugin_docs"""
    assert plugin_docs.OUT.read_text(encoding="utf-8") == plugin_docs.render(), \
        "docs/plugins.md is stale: run python -m optical_models.app.plugin_docs"


def test_the_check_sees_a_changed_docstring(monkeypatch):
    """The comparison above can fail: an edited parameter row changes the generated text."""
    from integrators.auto import AutoIntegrator
    before = plugin_docs.render()
    monkeypatch.setattr(AutoIntegrator, "__doc__", AutoIntegrator.__doc__.replace("(Default: 0.01)", "(Default: 0.5)"))
    after = plugin_docs.render()
    assert after != before and "(Default: 0.5)" in after


def test_every_plugin_section_has_its_table():
    names = [name for name, _, _ in plugin_docs.plugins()]
    assert len(names) == len(set(names)), names
    for name in ("dvr", "blinn", "dvr_absorption", "dvr_single_scatter", "dvr_multiple_mc", "dvr_auto"):
        assert name in names


def test_architecture_names_every_module():
    text = (ROOT / "docs" / "architecture.md").read_text(encoding="utf-8")
    missing = [str(p.relative_to(ROOT)) for top in ("optical_models", "integrators", "benchmarks")
               for p in sorted((ROOT / top).rglob("*.py")) if p.name != "__init__.py" and p.name not in text]
    assert not missing, "docs/architecture.md does not name: %s" % ", ".join(missing)
