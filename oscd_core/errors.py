"""The project's own exception types for errors a user can cause.

Each message says what went wrong and what to do; the CLI prints it as one line.
"""


class OscdError(Exception):
    """Base class of every user-facing oscd error."""


class InputError(OscdError):
    """A path, image or model given by the user is missing, empty or unreadable."""


class ReconstructionError(OscdError):
    """SfM or training could not produce a usable reference scene."""


class LocalisationError(OscdError):
    """A frame could not be localised against the reference (never fatal for a round)."""


class StoreError(OscdError):
    """The campaign store is missing, locked or inconsistent."""
