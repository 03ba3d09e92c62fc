"""Perception: monocular depth on the FOB video → tip-to-carina distance, airway zone, cue
and the lumen-alignment overlay."""
