"""Alias of `spherevlad_ros.io.datasets` for work in flight on the old layout; import `spherevlad_ros.io.datasets`.

The same module object (monkeypatching either name patches both). Remove once nothing imports this name.
"""

import importlib
import sys

sys.modules[__name__] = importlib.import_module("spherevlad_ros.io.datasets")
