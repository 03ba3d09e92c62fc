"""The shape-aware NMPC (CasADi) that turns the operator's tip reference into tendon and
insertion requests, and its 50 Hz service."""
