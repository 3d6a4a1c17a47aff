"""Adaptation to malfunctions: the malfunction trigger (paper, section "Proposed Method")."""

from coadapt.adapt.trigger import MODES, MalfunctionTrigger, TriggerState, detection_events

__all__ = ["MODES", "MalfunctionTrigger", "TriggerState", "detection_events"]
