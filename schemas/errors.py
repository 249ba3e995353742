"""Errors raised when data or configuration breaks the on-disk contract."""

from __future__ import annotations


class ContractError(ValueError):
    """A value does not satisfy the dataset contract.

    ``field`` names the offending field with a dotted path (``quality.min_ch_f1``,
    ``sequences[3].joints``) so that a user can find it in their recipe or data.
    """

    def __init__(self, field: str, message: str):
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}")


class RecipeError(ContractError):
    """A recipe is invalid; raised before any work starts."""


class DatasetError(ContractError):
    """A dataset on disk is missing, corrupt, truncated or inconsistent with its lock.

    ``field`` is the path of the offending file relative to the dataset root.
    """
