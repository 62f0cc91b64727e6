"""The models: the cue at the head, trapezoidal rate profiles, the platform geometry and its actuators."""
