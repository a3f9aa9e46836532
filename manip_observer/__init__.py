"""manip_observer: joint-velocity estimation for position-only arms."""

__version__ = '0.1.0'
