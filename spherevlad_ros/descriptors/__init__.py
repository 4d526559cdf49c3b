"""Global place descriptors behind one interface (`Descriptor`), so the evaluator and the pipeline treat
SphereVLAD++, SphereVLAD and Scan Context alike."""

from spherevlad_ros.descriptors.base import Descriptor

__all__ = ["Descriptor"]
