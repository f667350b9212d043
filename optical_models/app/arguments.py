"""Argument types and checks shared by the subcommands of ``optical-models`` (cli, fit_cli)."""
import argparse
import math

from optical_models.errors import InputError


def count(text):
    """A positive integer; integral float notation (1e9) is accepted."""
    try:
        value = float(text)
        n = int(value)
    except (ValueError, OverflowError):
        raise argparse.ArgumentTypeError("%r is not a positive integer" % text) from None
    if value != n or n < 1:
        raise argparse.ArgumentTypeError("%r is not a positive integer" % text)
    return n


def positive(text):
    """A positive finite number."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError("%r is not a number" % text) from None
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError("%r is not a positive finite number" % text)
    return value


def refuse(mode, **options):
    """Refuse every given option (value not None/False) that does not apply to ``mode``."""
    for name, value in options.items():
        if value not in (None, False, []):
            raise InputError("--%s: does not apply %s" % (name.replace("_", "-"), mode))
