"""Person detectors for 2D range data: DROW3 and DR-SPAAM (SPEC section 3), and the
light student (``student.py``) that runs over the whole scan.

Networks only: no loss, optimiser or device logic. Parameter names are the release's,
so its state_dicts load unchanged.
"""

from common.perception.models.blocks import DetectorOutput
from common.perception.models.checkpoints import (
    ArchConfig,
    CheckpointError,
    Network,
    build_model,
    from_reference_checkpoint,
)
from common.perception.models.dr_spaam import DRSPAAM, SpatialAttentionMemory, StreamOutput
from common.perception.models.drow3 import DROW3
from common.perception.models.student import Student

__all__ = [
    "DROW3",
    "DRSPAAM",
    "ArchConfig",
    "CheckpointError",
    "DetectorOutput",
    "Network",
    "SpatialAttentionMemory",
    "StreamOutput",
    "Student",
    "build_model",
    "from_reference_checkpoint",
]
