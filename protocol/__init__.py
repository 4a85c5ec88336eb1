"""The measuring principle as data and as a state machine."""
