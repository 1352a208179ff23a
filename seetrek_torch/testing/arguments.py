"""Argument descriptions for the error messages of the test scaffolding."""

from __future__ import annotations

from torch import Tensor

__all__ = ["describe"]


def describe(value: object) -> str:
    """Short description of an argument for error messages: a tensor's dtype and shape, else its type."""
    if isinstance(value, Tensor):
        return f"{value.dtype} tensor of shape {tuple(value.shape)}"
    return type(value).__name__
