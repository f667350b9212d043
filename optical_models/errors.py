"""The one exception type for bad user input.

The CLI turns an ``InputError`` into a one-line message and exit code 2.
Raise it with a message that names the file, the field and the offending
value, e.g. ``InputError("neghip.nhdr: field 'sizes': 64 64 63 does not match
the file length 262144 bytes")``. The message is kept to one line: control
characters (a newline inside a quoted file line or a library's message) are
written as escapes.
"""
import re

_CONTROL = re.compile(r"[\x00-\x1f\x7f]")


class InputError(ValueError):
    """Bad user input (file, field, value named in the message)."""

    def __init__(self, message="", *args):
        text = _CONTROL.sub(lambda m: "\\x%02x" % ord(m.group()), str(message).strip())
        super().__init__(text, *args)
