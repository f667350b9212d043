"""Volumes shipped with the package (provenance and licences in README.md): the embedded default
volume (bucky) and the small volumes the tests, the demo and ``optical-models bench`` read."""
import pathlib

DIR = pathlib.Path(__file__).resolve().parent


def path(name):
    """The path of shipped file ``name`` (e.g. ``"neghip_64x64x64_uint8.nhdr"``)."""
    return DIR / name
