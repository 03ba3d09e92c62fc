"""A simulated Operator A for trials and the demo: follows the cue and the lumen vector
through the joystick with human-like reaction time, noise and corrections."""
