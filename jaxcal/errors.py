"""The errors jaxcal raises on purpose.

`InputError` is bad input: data, files or options that cannot give a calibration. Its
message says what is wrong and what to do next; the CLI prints it on one line and exits
with code 2. Bad configuration of an engine is a plain `ValueError` raised when the engine
is built (`jaxcal.core.engines`). Failures that depend on the data inside a traced solve
are status codes (`jaxcal.core.status.Status`), never exceptions.
"""


class InputError(ValueError):
    """Bad input: the message says what is wrong and what to do. The CLI prints it on one
    line and exits with code 2."""
