"""The safety supervisor: the procedure state machine, the only publisher of approved
commands, per-stream deadlines, liveliness, e-stop latch and interlocks."""
