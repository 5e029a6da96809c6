"""``app.core.analysis`` is :mod:`app.core.tensor.analysis`, under the import path the README has always shown."""

import sys

from app.core.tensor import analysis

sys.modules[__name__] = analysis
