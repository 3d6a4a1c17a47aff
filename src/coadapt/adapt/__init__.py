"""Adaptation to malfunctions: the malfunction trigger (paper, section "Proposed Method")."""

from coadapt.adapt.events import detection_events
from coadapt.adapt.trigger import MODES, MalfunctionTrigger, TriggerState

__all__ = ["MODES", "MalfunctionTrigger", "TriggerState", "detection_events"]
