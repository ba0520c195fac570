"""d3rlpy, imported without its noise.

d3rlpy imports the legacy ``gym`` package, whose import prints a multi-line deprecation notice to
stderr, and logs every model build at info level through structlog. Neither helps an lfbl user: the
notice is dropped at import and d3rlpy's logger is set to warnings and above.
"""

from __future__ import annotations

import contextlib
import io
import logging

with contextlib.redirect_stderr(io.StringIO()):
    import d3rlpy

import structlog

structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))

__all__ = ["d3rlpy"]
