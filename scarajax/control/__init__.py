"""Controllers of the lecture notes (SPEC section 4)."""

from .base import Controller as Controller
