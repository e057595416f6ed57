"""Errors raised by the stage drivers."""
from needle.errors import UserError


class DriveError(UserError):
    """A drive could not be configured or brought into the requested state."""


class MotionRefused(DriveError):
    """A motion command was given to an axis that is not OPERATION ENABLED or has a latched fault
    (quick stop, heartbeat loss, EMCY): nothing moves until `StageBus.reset_faults()`."""
