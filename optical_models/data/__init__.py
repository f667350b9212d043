"""Volumes shipped with the package (provenance and licences in README.md): the embedded default
volume (bucky) and the small volumes the tests, the demo and ``optical-models bench`` read."""
import pathlib

DIR = pathlib.Path(__file__).resolve().parent     # the folder holding them
