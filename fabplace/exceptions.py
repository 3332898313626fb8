"""Exception types raised by fabplace."""


class FabplaceError(Exception):
    """Base class of every error fabplace raises on purpose."""


class NotFittedError(FabplaceError, ValueError, AttributeError):
    """An estimator was used before ``fit`` (mirrors scikit-learn's ``NotFittedError``)."""


class FormatError(FabplaceError, ValueError):
    """A saved file is missing, truncated, corrupt, of the wrong kind or of an unknown version."""


class ImageError(FabplaceError, ValueError):
    """An image could not be read or is unusable (empty, wrong shape or dtype)."""


class DatasetError(FabplaceError, ValueError):
    """A dataset folder does not follow layout v1."""
